// Geometry of the review page, in the project's conventions (mapping/geometry): column
// vectors, 4×4 T_a_b row-major (maps frame b to frame a), KITTI camera axes (x right, y down,
// z forward), KITTI boxes (location = bottom centre, dims = [h, w, l], rotation_y about y; the
// car's length runs along its own x axis). Labels are in the reference camera frame and
// project through the full P (KITTI P2).

export const CAMERA_HEIGHT = 1.65; // metres: the ground plane is y = 1.65 in the camera (KITTI)
export const DEFAULT_DIMS = [1.53, 1.63, 3.88]; // h, w, l metres: KITTI's mean car
export const NEAR = 0.1; // metres in front of the camera where drawn edges are cut

// Box edges as pairs of corner indices (mapping.geometry.boxes.BOX_EDGES); 0, 1, 4, 5 are
// the front face.
export const BOX_EDGES = [
  [0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
  [0, 4], [1, 5], [2, 6], [3, 7],
];
const CORNER_X = [1, 1, -1, -1, 1, 1, -1, -1]; // × l/2
const CORNER_Y = [0, 0, 0, 0, -1, -1, -1, -1]; // × h
const CORNER_Z = [1, -1, -1, 1, 1, -1, -1, 1]; // × w/2

/** Corners (8 × [x, y, z], camera frame) of a KITTI box, as mapping.geometry.boxes.box_corners. */
export function boxCorners(dims, location, rotationY) {
  const [h, w, l] = dims;
  const c = Math.cos(rotationY);
  const s = Math.sin(rotationY);
  const corners = [];
  for (let i = 0; i < 8; i++) {
    const x = CORNER_X[i] * 0.5 * l;
    const y = CORNER_Y[i] * h;
    const z = CORNER_Z[i] * 0.5 * w;
    corners.push([c * x + s * z + location[0], y + location[1], c * z - s * x + location[2]]);
  }
  return corners;
}

/** The centre of a box's bottom front edge (where its heading points), camera frame. */
export function frontPoint(dims, location, rotationY) {
  const half = 0.5 * dims[2];
  return [
    location[0] + half * Math.cos(rotationY),
    location[1],
    location[2] - half * Math.sin(rotationY),
  ];
}

/** Pixel [u, v] and depth of a camera-frame point through the 3×4 P (12 numbers, row-major). */
export function project(P, p) {
  const u = P[0] * p[0] + P[1] * p[1] + P[2] * p[2] + P[3];
  const v = P[4] * p[0] + P[5] * p[1] + P[6] * p[2] + P[7];
  const w = P[8] * p[0] + P[9] * p[1] + P[10] * p[2] + P[11];
  return [u / w, v / w, w];
}

/** The part of segment a–b (camera frame) in front of the near plane, or null. */
export function clipNear(a, b, near = NEAR) {
  const ina = a[2] >= near;
  const inb = b[2] >= near;
  if (ina && inb) return [a, b];
  if (!ina && !inb) return null;
  const t = (near - a[2]) / (b[2] - a[2]);
  const cut = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), near];
  return ina ? [a, cut] : [cut, b];
}

/** The projected segments ([[u, v], [u, v]]) of a polyline's edges, near-plane cut. */
export function projectEdges(P, points, edges) {
  const out = [];
  for (const [i, j] of edges) {
    const seg = clipNear(points[i], points[j]);
    if (!seg) continue;
    const a = project(P, seg[0]);
    const b = project(P, seg[1]);
    out.push([[a[0], a[1]], [b[0], b[1]]]);
  }
  return out;
}

/** p (3) through T (16 numbers, row-major 4×4). */
export function transformPoint(T, p) {
  return [
    T[0] * p[0] + T[1] * p[1] + T[2] * p[2] + T[3],
    T[4] * p[0] + T[5] * p[1] + T[6] * p[2] + T[7],
    T[8] * p[0] + T[9] * p[1] + T[10] * p[2] + T[11],
  ];
}

/** v (3) through T's rotation only (a direction or a displacement). */
export function rotateVector(T, v) {
  return [
    T[0] * v[0] + T[1] * v[1] + T[2] * v[2],
    T[4] * v[0] + T[5] * v[1] + T[6] * v[2],
    T[8] * v[0] + T[9] * v[1] + T[10] * v[2],
  ];
}

/** The inverse of a rigid 4×4 transform (16 numbers, row-major): T_b_a from T_a_b. */
export function invertRigid(T) {
  const R = [T[0], T[1], T[2], T[4], T[5], T[6], T[8], T[9], T[10]];
  const t = [T[3], T[7], T[11]];
  const Rt = [R[0], R[3], R[6], R[1], R[4], R[7], R[2], R[5], R[8]];
  const ti = [
    -(Rt[0] * t[0] + Rt[1] * t[1] + Rt[2] * t[2]),
    -(Rt[3] * t[0] + Rt[4] * t[1] + Rt[5] * t[2]),
    -(Rt[6] * t[0] + Rt[7] * t[1] + Rt[8] * t[2]),
  ];
  return [Rt[0], Rt[1], Rt[2], ti[0], Rt[3], Rt[4], Rt[5], ti[1], Rt[6], Rt[7], Rt[8], ti[2],
    0, 0, 0, 1];
}

/** A 12- or 16-number pose as 16 numbers. */
export function asPose16(T) {
  return T.length === 16 ? T : [...T, 0, 0, 0, 1];
}

/** Wraps an angle to [-π, π). */
export function wrapAngle(a) {
  return a - 2 * Math.PI * Math.floor((a + Math.PI) / (2 * Math.PI));
}

/** The heading about y of a frame rotated by T's rotation: rotation_y of its x axis. */
export function yawOf(T) {
  // R_y(θ) x̂ = (cos θ, 0, −sin θ): θ = atan2(−R[2][0], R[0][0]).
  return Math.atan2(-T[8], T[0]);
}

/** A camera-frame box in the world: [location_world, yaw_world] through T_world_cam. */
export function boxToWorld(T_world_cam, location, rotationY) {
  return [transformPoint(T_world_cam, location), wrapAngle(rotationY + yawOf(T_world_cam))];
}

/** A world box in a frame's camera: [location_cam, rotation_y] through T_world_cam. */
export function boxToCamera(T_world_cam, locationWorld, yawWorld) {
  const T_cam_world = invertRigid(T_world_cam);
  return [transformPoint(T_cam_world, locationWorld), wrapAngle(yawWorld - yawOf(T_world_cam))];
}

/** The optical centre c (camera frame) and the direction d of pixel [u, v]'s ray, X = c + λd,
 * for P = [M | p4]: c = −M⁻¹ p4, d = M⁻¹ [u, v, 1]. */
export function pixelRay(P, u, v) {
  const M = [P[0], P[1], P[2], P[4], P[5], P[6], P[8], P[9], P[10]];
  const Minv = invert3(M);
  const p4 = [P[3], P[7], P[11]];
  const c = mul3(Minv, p4).map((x) => -x);
  const d = mul3(Minv, [u, v, 1]);
  return [c, d];
}

/** Lifts a 2D box drawn on the image onto the ground: the ray through its bottom edge's centre
 * meets the plane y = CAMERA_HEIGHT there; the box is pushed back along the ray's ground
 * direction by half its length (the bottom edge is the car's near face, not its centre) and
 * faces the camera's forward axis. Returns {location, rotation_y, dims}, or null when the
 * edge is on or above the horizon. */
export function liftToGround(P, bbox, dims = DEFAULT_DIMS, height = CAMERA_HEIGHT) {
  const u = 0.5 * (bbox[0] + bbox[2]);
  const v = bbox[3];
  const [c, d] = pixelRay(P, u, v);
  if (d[1] <= 1e-9) return null;
  const lambda = (height - c[1]) / d[1];
  if (lambda <= 0) return null;
  const ground = [c[0] + lambda * d[0], height, c[2] + lambda * d[2]];
  const horizontal = Math.hypot(d[0], d[2]);
  const push = 0.5 * dims[2];
  const location = [
    ground[0] + (push * d[0]) / horizontal,
    height,
    ground[2] + (push * d[2]) / horizontal,
  ];
  return { location, rotation_y: -Math.PI / 2, dims: [...dims] };
}

function invert3(m) {
  const [a, b, c, d, e, f, g, h, i] = m;
  const A = e * i - f * h;
  const B = -(d * i - f * g);
  const C = d * h - e * g;
  const det = a * A + b * B + c * C;
  return [
    A / det, -(b * i - c * h) / det, (b * f - c * e) / det,
    B / det, (a * i - c * g) / det, -(a * f - c * d) / det,
    C / det, -(a * h - b * g) / det, (a * e - b * d) / det,
  ];
}

function mul3(m, v) {
  return [
    m[0] * v[0] + m[1] * v[1] + m[2] * v[2],
    m[3] * v[0] + m[4] * v[1] + m[5] * v[2],
    m[6] * v[0] + m[7] * v[1] + m[8] * v[2],
  ];
}
