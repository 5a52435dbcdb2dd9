// TEMPORARY: the review bundle and all labels built from the routes that exist before the
// review routes land (session, frames, map, per-frame labels). Removed once they are there.

export async function bundleFromParts(api, id) {
  const session = await api.session(id);
  const { indices } = await api.json("GET", `/sessions/${id}/frames`);
  const frames = await Promise.all(
    indices.map((k) => api.json("GET", `/sessions/${id}/frames/${k}`)),
  );
  const map = await api.json("GET", `/sessions/${id}/map`);
  const cars = map.landmarks.map((lm) => ({
    id: lm.id,
    origin: "machine",
    motion: lm.status === "moving" ? "moving" : "parked",
    location_world: lm.location_world,
    yaw_world: lm.yaw_world,
    R_world_obj: lm.R_world_obj,
    dims: lm.dims,
    frames: lm.frames,
    corrections: [],
    heading_vouched: lm.status === "moving",
  }));
  return {
    session_id: id,
    version: session.map_revision,
    camera: session.camera,
    frames: frames.map((f) => ({ index: f.index, T_world_cam: f.T_world_cam })),
    cars,
    reviewed: [],
    corrections: [],
  };
}

export async function labelsFromParts(api, id) {
  const { indices } = await api.json("GET", `/sessions/${id}/frames`);
  const frames = await Promise.all(
    indices.map((k) => api.json("GET", `/sessions/${id}/frames/${k}/labels`)),
  );
  return { session_id: id, frames: frames.map((f) => ({ index: f.index, labels: f.labels })) };
}
