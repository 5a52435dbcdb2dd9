// The review page: an API key typed once per tab, the tenant's sessions, then one drive —
// frame slider and keys, the frame image with its labels, the bird's-eye view, the selected
// car's crops — and its corrections. Every edit is one correction posted to the service; the
// page then redraws from what the service answers (the review bundle and every frame's
// labels, fetched again), so what it shows is always the server's state.

import { Api, ApiError } from "./api.js";
import { BevView } from "./bev_view.js";
import { CropStrip } from "./crops.js";
import {
  asPose16,
  boxToCamera,
  invertRigid,
  liftToGround,
  rotateVector,
  wrapAngle,
  yawOf,
} from "./geometry.js";
import { ImageView } from "./image_view.js";
import { ImageCache } from "./images.js";

const KEY_STORE = "selfsup3d.review.apiKey";
const REVIEWER_STORE = "selfsup3d.review.reviewer";
const PREFETCH = 3; // frames' images fetched ahead of the current one

const $ = (id) => document.getElementById(id);

const state = {
  api: null,
  reviewer: "",
  sessionId: null,
  bundle: null,
  frames: [], // bundle frames in index order, each {index, T_world_cam (16), T_cam_world}
  cars: new Map(), // car id -> bundle car
  labels: new Map(), // frame index -> labels
  pos: 0, // position of the current frame in `frames`
  selected: [], // car ids: the first, and the second for a merge
  addMode: false,
  images: null,
};

// Frame-change times (ms: the synchronous redraw after the frame changes, image swap
// included when the image is cached), for tests and benches to read.
const timings = { frameChanges: [], last: null, loads: [], edits: [], syncs: [] };
window.reviewTimings = timings;

let imageView;
let bevView;
let crops;

function setStatus(value) {
  document.body.dataset.state = value;
}

function showMessage(text, kind = "info") {
  const node = $("message");
  node.textContent = text;
  node.className = kind;
  node.dataset.correction = "";
  node.hidden = !text;
}

// ---------------------------------------------------------------- key and sessions

function boot() {
  imageView = new ImageView($("image-view"), { onSelect: select, onDrawBox: addBox });
  bevView = new BevView($("bev-view"), { onSelect: select, onMove: moveCar, onRotate: rotateCar });
  $("key-form").addEventListener("submit", (event) => {
    event.preventDefault();
    const key = $("api-key").value.trim();
    const reviewer = $("reviewer").value.trim();
    if (!key || !reviewer) {
      showMessage("Give an API key and your name.", "error");
      return;
    }
    sessionStorage.setItem(KEY_STORE, key);
    sessionStorage.setItem(REVIEWER_STORE, reviewer);
    start();
  });
  $("forget-key").addEventListener("click", () => {
    sessionStorage.removeItem(KEY_STORE);
    location.hash = "";
    showKeyForm("");
  });
  $("back").addEventListener("click", () => {
    location.hash = "";
    showSessions();
  });
  wireToolbar();
  document.addEventListener("keydown", onKey);
  start();
}

function start() {
  const key = sessionStorage.getItem(KEY_STORE);
  state.reviewer = sessionStorage.getItem(REVIEWER_STORE) || "";
  if (!key || !state.reviewer) {
    showKeyForm("");
    return;
  }
  state.api = new Api(key);
  $("key-form").hidden = true;
  $("who").hidden = false;
  $("who-name").textContent = state.reviewer;
  const params = new URLSearchParams(location.hash.slice(1));
  if (params.get("session")) {
    openSession(params.get("session"), Number(params.get("frame") || 0));
  } else {
    showSessions();
  }
}

function showKeyForm(message) {
  state.api = null;
  $("key-form").hidden = false;
  $("who").hidden = true;
  $("sessions").hidden = true;
  $("drive").hidden = true;
  $("reviewer").value = sessionStorage.getItem(REVIEWER_STORE) || "";
  showMessage(message, message ? "error" : "info");
  setStatus("key");
}

/** Shows ``err`` (an ApiError or another failure); a 401 asks for the key again. */
function failed(err, what) {
  if (err instanceof ApiError && err.status === 401) {
    sessionStorage.removeItem(KEY_STORE);
    showKeyForm(`The service refused the API key (${err.message}).`);
    return;
  }
  const field = err instanceof ApiError && err.field ? ` [${err.field}]` : "";
  showMessage(`${what}: ${err.message}${field}`, "error");
  setStatus("ready");
}

async function showSessions() {
  $("drive").hidden = true;
  $("sessions").hidden = false;
  setStatus("loading");
  try {
    const { sessions } = await state.api.sessions();
    const body = $("session-rows");
    body.replaceChildren();
    for (const s of sessions) {
      const row = document.createElement("tr");
      row.dataset.session = s.id;
      for (const text of [s.name || "(unnamed)", s.frames, s.status, s.id]) {
        const cell = document.createElement("td");
        cell.textContent = text;
        row.appendChild(cell);
      }
      const cell = document.createElement("td");
      const button = document.createElement("button");
      button.textContent = "Review";
      button.className = "open-session";
      button.addEventListener("click", () => openSession(s.id, 0));
      cell.appendChild(button);
      row.appendChild(cell);
      body.appendChild(row);
    }
    $("no-sessions").hidden = sessions.length > 0;
    showMessage("");
    setStatus("sessions");
  } catch (err) {
    failed(err, "Could not list the sessions");
  }
}

// ---------------------------------------------------------------- one drive

async function openSession(id, frameIndex) {
  $("sessions").hidden = true;
  $("drive").hidden = false;
  if (state.images) state.images.clear();
  state.sessionId = id;
  hashFrame = null;
  state.selected = [];
  state.images = new ImageCache(state.api, id, new Set());
  crops = new CropStrip($("crops"), state.images, (index) => goToIndex(index));
  state.bundle = null;
  $("review-first").value = "";
  $("review-last").value = "";
  showMessage("");
  try {
    await load();
    goToIndex(frameIndex);
    setStatus("ready");
  } catch (err) {
    failed(err, "Could not open the session");
  }
}

/** Fetches the review bundle and every frame's labels, of one session version (fetched again
 * while another edit lands between the two); redraws the drive-wide parts. */
async function load() {
  setStatus("loading");
  const t0 = performance.now();
  let bundle;
  let labels;
  for (let attempt = 0; attempt < 4; attempt++) {
    [bundle, labels] = await Promise.all([
      state.api.bundle(state.sessionId),
      state.api.labels(state.sessionId),
    ]);
    if (bundle.version === labels.version) break;
  }
  applyBundle(bundle, labels.frames);
  timings.loads.push(performance.now() - t0);
}

/** The frames within this many of the current one come first after an edit. */
const NEAR_FRAMES = 30;

/** After an edit: the bundle and the labels of the frames near the current one (the page
 * redraws from them at once), then, from the function it returns, every frame's labels
 * (a version that moved on between the two: everything again). */
async function refresh() {
  const here = currentFrame() ? currentFrame().index : 0;
  const [bundle, near] = await Promise.all([
    state.api.bundle(state.sessionId),
    state.api.labels(state.sessionId, Math.max(0, here - NEAR_FRAMES), here + NEAR_FRAMES),
  ]);
  if (bundle.version !== near.version) {
    await load();
    return async () => {};
  }
  applyBundle(bundle, near.frames, true);
  return async () => {
    const all = await state.api.labels(state.sessionId);
    if (all.version !== state.bundle.version) await load();
    else state.labels = new Map(all.frames.map((frame) => [frame.index, frame.labels]));
  };
}

/** Takes a bundle and the labels of some frames (``merge``: over those the page has, else
 * for all); redraws the drive-wide parts. */
function applyBundle(bundle, frames, merge = false) {
  state.bundle = bundle;
  state.frames = bundle.frames
    .map((frame) => {
      const T_world_cam = asPose16(frame.T_world_cam);
      return { index: frame.index, T_world_cam, T_cam_world: invertRigid(T_world_cam) };
    })
    .sort((a, b) => a.index - b.index);
  state.cars = new Map(bundle.cars.map((car) => [car.id, car]));
  state.images.withImage = new Set(bundle.frames.filter((f) => f.has_image).map((f) => f.index));
  if (!merge) state.labels = new Map();
  for (const frame of frames) state.labels.set(frame.index, frame.labels);
  state.selected = state.selected.filter((id) => state.cars.has(id) || labelledAnywhere(id));
  document.body.dataset.version = bundle.version;
  $("session-name").textContent = bundle.session_id;
  const { camera } = bundle;
  imageView.setCamera(camera.width, camera.height);
  bevView.setBundle(bundle);
  const slider = $("frame-slider");
  slider.max = Math.max(0, state.frames.length - 1);
  slider.disabled = state.frames.length === 0;
  drawReviewed();
  drawCorrections();
  const last = state.frames.length ? state.frames[state.frames.length - 1].index : 0;
  if (!$("review-first").value) $("review-first").value = state.frames.length ? state.frames[0].index : 0;
  if (!$("review-last").value) $("review-last").value = last;
}

function labelledAnywhere(id) {
  for (const labels of state.labels.values()) if (labels.some((l) => l.track_id === id)) return true;
  return false;
}

function goToIndex(index) {
  const pos = state.frames.findIndex((frame) => frame.index >= index);
  showFrame(pos < 0 ? state.frames.length - 1 : pos);
}

/** Draws frame ``pos`` (a position in ``state.frames``); times the redraw. */
function showFrame(pos) {
  if (!state.frames.length) {
    imageView.draw(state.bundle ? state.bundle.camera.P : [], 0, [], []);
    return;
  }
  const t0 = performance.now();
  state.pos = Math.min(Math.max(0, pos), state.frames.length - 1);
  const frame = state.frames[state.pos];
  const labels = state.labels.get(frame.index) || [];
  imageView.draw(state.bundle.camera.P, frame.index, labels, state.selected);
  bevView.draw(frame.T_world_cam, frame.index, labels, state.selected);
  const cached = state.images.peek(frame.index);
  if (cached !== undefined) imageView.setImage(cached ? cached.url : null, frame.index);
  $("frame-slider").value = state.pos;
  $("frame-number").textContent = frame.index;
  $("frame-count").textContent = state.frames[state.frames.length - 1].index;
  $("frame-labels").textContent = labels.length;
  $("frame-reviewed").hidden = !isReviewed(frame.index);
  crops.mark(frame.index);
  drawCarPanel();
  const elapsed = performance.now() - t0;
  timings.last = elapsed;
  timings.frameChanges.push(elapsed);
  if (timings.frameChanges.length > 2000) timings.frameChanges.shift();
  if (cached === undefined) {
    state.images.get(frame.index).then((entry) => {
      if (state.frames[state.pos] && state.frames[state.pos].index === frame.index) {
        imageView.setImage(entry ? entry.url : null, frame.index);
      }
    }, () => imageView.setImage(null, frame.index));
  }
  for (let k = 1; k <= PREFETCH; k++) {
    const next = state.frames[state.pos + k];
    if (next) state.images.get(next.index).catch(() => {});
  }
  scheduleHash();
}

// The address keeps the session and frame, so that a reload comes back to them: written when
// the frame changes, at most every HASH_MS while scrubbing (browsers throttle history calls),
// the last change always written.
const HASH_MS = 300;
let hashTimer = null;
let hashWritten = 0;
let hashFrame = null;

function scheduleHash() {
  const frame = state.frames[state.pos];
  const index = frame ? frame.index : 0;
  if (index === hashFrame) return;
  hashFrame = index;
  clearTimeout(hashTimer);
  const write = () => {
    hashWritten = performance.now();
    history.replaceState(null, "", `#session=${encodeURIComponent(state.sessionId)}&frame=${index}`);
  };
  const wait = hashWritten + HASH_MS - performance.now();
  if (wait <= 0) write();
  else hashTimer = setTimeout(write, wait);
}

function currentFrame() {
  return state.frames[state.pos];
}

function currentLabel(id) {
  const frame = currentFrame();
  return (state.labels.get(frame.index) || []).find((l) => l.track_id === id) || null;
}

function isReviewed(index) {
  return (state.bundle.reviewed || []).some(([a, b]) => a <= index && index <= b);
}

/** Selects car ``id``; ``additive`` (shift) makes it the second of two (for a merge). */
function select(id, additive) {
  if (additive && state.selected.length && state.selected[0] !== id) {
    state.selected = [state.selected[0], id];
  } else if (!additive || !state.selected.length) {
    state.selected = [id];
  }
  redraw();
}

function redraw() {
  showFrame(state.pos);
  crops.show(state.selected[0] ?? null, state.frames.map((f) => f.index), state.labels,
    currentFrame() ? currentFrame().index : null);
}

// ---------------------------------------------------------------- panels

function drawCarPanel() {
  const id = state.selected[0];
  const panel = $("car-panel");
  if (id === undefined) {
    panel.hidden = true;
    return;
  }
  panel.hidden = false;
  const car = state.cars.get(id);
  const label = currentLabel(id);
  $("car-id").textContent = `L${id}`;
  $("car-origin").textContent = label ? label.origin || "machine" : car ? car.origin : "?";
  $("car-motion").textContent = car ? car.motion : "?";
  $("car-frames").textContent = car && car.frames.length ? `${car.frames[0]}–${car.frames[1]}` : "—";
  $("car-second").textContent = state.selected[1] !== undefined ? `L${state.selected[1]}` : "—";
  const dims = label ? label.dims : car ? car.dims : null;
  if (dims && document.activeElement?.closest?.("#size-form") == null) {
    ["dim-h", "dim-w", "dim-l"].forEach((name, i) => {
      $(name).value = dims[i].toFixed(2);
    });
  }
  $("merge").disabled = state.selected.length !== 2;
}

function drawReviewed() {
  const ranges = state.bundle.reviewed || [];
  const list = $("reviewed-list");
  list.textContent = ranges.length ? ranges.map(([a, b]) => `${a}–${b}`).join(", ") : "none";
  const first = state.frames.length ? state.frames[0].index : 0;
  const last = state.frames.length ? state.frames[state.frames.length - 1].index : 0;
  const span = Math.max(1, last - first);
  const stops = ranges.map(([a, b]) => {
    const p = (100 * (a - first)) / span;
    const q = (100 * (b - first)) / span;
    return `transparent ${p}%, var(--reviewed) ${p}%, var(--reviewed) ${q}%, transparent ${q}%`;
  });
  $("frame-slider").style.background = stops.length
    ? `linear-gradient(to right, ${stops.join(", ")})`
    : "";
}

function drawCorrections() {
  const list = $("corrections");
  list.replaceChildren();
  const corrections = state.bundle.corrections || [];
  for (const c of corrections.slice(-30).reverse()) {
    const item = document.createElement("li");
    item.dataset.correction = c.id;
    const car = c.landmark !== null && c.landmark !== undefined ? ` L${c.landmark}` : "";
    item.textContent = `${c.id} ${c.op}${car} by ${c.reviewer}`;
    list.appendChild(item);
  }
  $("corrections-count").textContent = corrections.length;
}

// ---------------------------------------------------------------- edits

let editing = false;

/** Posts ``op`` (with the revision the page shows and the reviewer), then reloads. A 409
 * names the correction it conflicts with, and the page reloads to show it. */
async function correct(op, after) {
  if (editing) return null;
  editing = true;
  setStatus("saving");
  const t0 = performance.now();
  const body = { ...op, revision: state.bundle.version, reviewer: state.reviewer };
  let answer = null;
  try {
    answer = await state.api.correct(state.sessionId, body);
    showMessage(`${answer.id}: ${answer.op}${answer.landmark != null ? ` L${answer.landmark}` : ""}`);
  } catch (err) {
    if (err instanceof ApiError && err.status === 409) {
      const named = err.correction && !err.message.includes(err.correction) ? ` (${err.correction})` : "";
      showMessage(`Conflict: ${err.message}${named} The page now shows the session as it is: ` +
        "check the car and edit again.", "error conflict");
      $("message").dataset.correction = err.correction || "";
    } else {
      failed(err, `Could not ${op.op.replace("_", " ")}`);
    }
  }
  let rest = null;
  try {
    rest = await refresh();
  } catch (err) {
    failed(err, "Could not reload the session");
  }
  if (answer && after) after(answer);
  redraw();
  timings.edits.push(performance.now() - t0); // the edit shown in this frame
  if (rest) {
    setStatus("syncing");
    try {
      await rest();
    } catch (err) {
      failed(err, "Could not reload the session");
    }
    timings.syncs.push(performance.now() - t0);
  }
  editing = false;
  redraw();
  setStatus("ready");
  return answer;
}

async function reload() {
  try {
    await load();
  } catch (err) {
    failed(err, "Could not reload the session");
  }
}

/** The car's box in the current frame's camera: its label here, else the map's box. */
function currentBox(id) {
  const label = currentLabel(id);
  if (label) return { dims: [...label.dims], location: [...label.location], rotation_y: label.rotation_y };
  const car = state.cars.get(id);
  if (!car) return null;
  const [location, rotationY] = boxToCamera(currentFrame().T_world_cam, car.location_world, car.yaw_world);
  return { dims: [...car.dims], location, rotation_y: rotationY };
}

function setBox(id, box) {
  return correct({ op: "set_box", landmark: id, frame: currentFrame().index, box });
}

/** Moves car ``id`` by ``dWorld`` (metres, world frame), in the current frame's camera. */
function moveCar(id, dWorld) {
  const box = currentBox(id);
  if (!box) return;
  const dCam = rotateVector(currentFrame().T_cam_world, dWorld);
  box.location = box.location.map((v, i) => v + dCam[i]);
  setBox(id, box);
}

/** Turns car ``id`` to heading ``yawWorld`` (world rotation about y). */
function rotateCar(id, yawWorld) {
  const box = currentBox(id);
  if (!box) return;
  box.rotation_y = wrapAngle(yawWorld - yawOf(currentFrame().T_world_cam));
  setBox(id, box);
}

function applySize() {
  const id = state.selected[0];
  const box = id !== undefined ? currentBox(id) : null;
  if (!box) return;
  const dims = ["dim-h", "dim-w", "dim-l"].map((name) => Number($(name).value));
  if (!dims.every((v) => Number.isFinite(v) && v > 0)) {
    showMessage("Sizes must be positive numbers of metres.", "error");
    return;
  }
  box.dims = dims;
  setBox(id, box);
}

function deleteSelected() {
  const id = state.selected[0];
  if (id === undefined) return;
  correct({ op: "delete", landmark: id }, () => {
    state.selected = [];
  });
}

function mergeSelected() {
  if (state.selected.length !== 2) {
    showMessage("Select two cars to merge (shift-click the second).", "error");
    return;
  }
  correct({ op: "merge", landmarks: [...state.selected] }, (answer) => {
    state.selected = [answer.landmark];
  });
}

function splitSelected() {
  const id = state.selected[0];
  if (id === undefined) return;
  correct({ op: "split", landmark: id, frame: currentFrame().index }, (answer) => {
    state.selected = [answer.landmark];
  });
}

function hideSelected() {
  const id = state.selected[0];
  if (id === undefined) return;
  const k = currentFrame().index;
  correct({ op: "hide", landmark: id, frames: [k, k] });
}

/** The selected car only in the frames of the range fields. */
function trimSelected() {
  const id = state.selected[0];
  if (id === undefined) {
    showMessage("Select a car to trim.", "error");
    return;
  }
  const range = frameRange();
  if (range) correct({ op: "trim", landmark: id, frames: range });
}

/** [first, last] from the range fields, or null (and a message). */
function frameRange() {
  const first = Number($("review-first").value);
  const last = Number($("review-last").value);
  const given = $("review-first").value !== "" && $("review-last").value !== "";
  if (!given || !Number.isInteger(first) || !Number.isInteger(last) || first > last) {
    showMessage("Give a frame range first ≤ last.", "error");
    return null;
  }
  return [first, last];
}

function setMotion(motion) {
  const id = state.selected[0];
  if (id === undefined) return;
  correct({ op: "set_motion", landmark: id, motion });
}

function toggleMotion() {
  const car = state.cars.get(state.selected[0]);
  if (car) setMotion(car.motion === "parked" ? "moving" : "parked");
}

function setAddMode(on) {
  state.addMode = on;
  imageView.setAddMode(on);
  $("add").classList.toggle("active", on);
  if (on) showMessage("Draw the missed car's box on the image (Esc cancels).");
}

/** A 2D box drawn on the image: lifted onto the ground under the camera, posted as an add. */
function addBox(bbox) {
  setAddMode(false);
  const box = liftToGround(state.bundle.camera.P, bbox);
  if (!box) {
    showMessage("The box's bottom edge is above the horizon: no ground under it.", "error");
    return;
  }
  correct({ op: "add", frame: currentFrame().index, box, motion: "parked" }, (answer) => {
    state.selected = [answer.landmark];
  });
}

/** Undoes this reviewer's last correction (the service's list, so a reload keeps it). */
async function undo() {
  const mine = (state.bundle.corrections || []).filter((c) => c.reviewer === state.reviewer);
  if (!mine.length) {
    showMessage("Nothing of yours to undo.", "error");
    return;
  }
  const last = mine.reduce((a, b) => (b.seq > a.seq ? b : a));
  if (editing) return;
  editing = true;
  setStatus("saving");
  try {
    await state.api.undo(state.sessionId, last.id);
    showMessage(`Undid ${last.id} (${last.op}).`);
  } catch (err) {
    failed(err, `Could not undo ${last.id}`);
  }
  await reload();
  editing = false;
  redraw();
  setStatus("ready");
}

function markReviewed(all) {
  const range = all
    ? [state.frames[0].index, state.frames[state.frames.length - 1].index]
    : frameRange();
  if (range) correct({ op: "mark_reviewed", frames: range });
}

function wireToolbar() {
  $("frame-slider").addEventListener("input", (e) => showFrame(Number(e.target.value)));
  $("prev").addEventListener("click", () => showFrame(state.pos - 1));
  $("next").addEventListener("click", () => showFrame(state.pos + 1));
  $("delete").addEventListener("click", deleteSelected);
  $("merge").addEventListener("click", mergeSelected);
  $("split").addEventListener("click", splitSelected);
  $("hide").addEventListener("click", hideSelected);
  $("trim").addEventListener("click", trimSelected);
  $("parked").addEventListener("click", () => setMotion("parked"));
  $("moving").addEventListener("click", () => setMotion("moving"));
  $("add").addEventListener("click", () => setAddMode(!state.addMode));
  $("undo").addEventListener("click", undo);
  $("mark-range").addEventListener("click", () => markReviewed(false));
  $("mark-all").addEventListener("click", () => markReviewed(true));
  $("range-from-here").addEventListener("click", () => {
    $("review-first").value = currentFrame().index;
  });
  $("range-to-here").addEventListener("click", () => {
    $("review-last").value = currentFrame().index;
  });
  $("size-form").addEventListener("submit", (event) => {
    event.preventDefault();
    applySize();
  });
}

function onKey(event) {
  if ($("drive").hidden || !state.bundle) return;
  const target = event.target;
  const typing = target instanceof HTMLInputElement && target.type !== "range";
  if (event.key === "Escape") {
    if (state.addMode) setAddMode(false);
    else {
      state.selected = [];
      redraw();
    }
    if (typing) target.blur();
    return;
  }
  if (typing || target instanceof HTMLTextAreaElement) return;
  const onSlider = target === $("frame-slider");
  const step = event.shiftKey ? 10 : 1;
  const ctrl = event.ctrlKey || event.metaKey;
  let handled = true;
  if (ctrl && (event.key === "z" || event.key === "Z")) undo();
  else if (ctrl) handled = false;
  else if (event.key === "ArrowRight" || event.key === "j" || event.key === "J") {
    if (!(onSlider && event.key === "ArrowRight")) showFrame(state.pos + step);
    else handled = false;
  } else if (event.key === "ArrowLeft" || event.key === "k" || event.key === "K") {
    if (!(onSlider && event.key === "ArrowLeft")) showFrame(state.pos - step);
    else handled = false;
  } else if (event.key === "Home" && !onSlider) showFrame(0);
  else if (event.key === "End" && !onSlider) showFrame(state.frames.length - 1);
  else if (event.key === "Delete" || event.key === "Backspace") deleteSelected();
  else if (event.key === "u") undo();
  else if (event.key === "a") setAddMode(!state.addMode);
  else if (event.key === "m") mergeSelected();
  else if (event.key === "s") splitSelected();
  else if (event.key === "h") hideSelected();
  else if (event.key === "p") toggleMotion();
  else handled = false;
  if (handled) event.preventDefault();
}

boot();
