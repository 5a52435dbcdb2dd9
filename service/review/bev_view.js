// The bird's-eye view: the world's x–z plane (x right, z up the screen; the poses' world frame,
// y down), the camera's path from the poses, every car of the map faintly and the cars
// labelled in the current frame boldly, where their labels put them. A car is selected by a
// click (shift: a second one), moved by a drag and turned by its handle; the view reports the
// world displacement or heading and leaves the correction to the page.

import { boxToWorld, transformPoint, wrapAngle } from "./geometry.js";
import { el, f, svgPoint } from "./svg.js";

const DEG = 180 / Math.PI;

/** Screen coordinates of a world point: x right, z up. */
function screen(p) {
  return [p[0], -p[2]];
}

export class BevView {
  /**
   * @param {SVGSVGElement} svg
   * @param {{onSelect(carId, additive), onMove(carId, dWorld), onRotate(carId, yawWorld)}} handlers
   */
  constructor(svg, handlers) {
    this.svg = svg;
    this.handlers = handlers;
    this.span = 60; // metres across the view
    this.path = el("polyline", { id: "camera-path" }, svg);
    this.ghosts = el("g", { id: "bev-map-cars" }, svg);
    this.current = el("g", { id: "bev-frame-cars" }, svg);
    this.cameraMark = el("path", { id: "bev-camera", d: "M0 -1.6L1 1L-1 1Z" }, svg);
    this.ghostById = new Map();
    this.touched = [];
    this.drag = null;
    this.center = [0, 0];
    this.size = [1, 1]; // the element's size in pixels, kept by a ResizeObserver: reading
    // it while drawing would force a layout on every frame change
    new ResizeObserver(([entry]) => {
      this.size = [entry.contentRect.width || 1, entry.contentRect.height || 1];
      this.updateViewBox();
    }).observe(svg);
    svg.addEventListener("pointermove", (e) => this.pointerMove(e));
    svg.addEventListener("pointerup", (e) => this.pointerUp(e));
    svg.addEventListener("pointercancel", () => this.cancelDrag());
    svg.addEventListener(
      "wheel",
      (e) => {
        e.preventDefault();
        this.span = Math.min(400, Math.max(10, this.span * (e.deltaY > 0 ? 1.15 : 1 / 1.15)));
        this.updateViewBox();
      },
      { passive: false },
    );
  }

  /** The drive's path and the map's cars (the review bundle), drawn once per bundle. */
  setBundle(bundle) {
    const points = bundle.frames.map((frame) => {
      const [x, y] = screen([frame.T_world_cam[3], 0, frame.T_world_cam[11]]);
      return `${f(x)},${f(y)}`;
    });
    this.path.setAttribute("points", points.join(" "));
    const ghosts = el("g", { id: "bev-map-cars" });
    this.ghostById = new Map();
    for (const car of bundle.cars) {
      const node = this.carNode(car.id, car.location_world, car.yaw_world, car.dims, [
        "ghost",
        `origin-${car.origin}`,
        `motion-${car.motion}`,
      ]);
      ghosts.appendChild(node);
      this.ghostById.set(car.id, node);
    }
    this.svg.replaceChild(ghosts, this.ghosts);
    this.ghosts = ghosts;
    this.touched = [];
  }

  carNode(id, locationWorld, yawWorld, dims, classes) {
    const [x, y] = screen(locationWorld);
    const [, w, l] = dims;
    const group = el("g", {
      class: ["bev-car", ...classes].join(" "),
      "data-car": id,
      "data-world": `${locationWorld[0].toFixed(3)},${locationWorld[2].toFixed(3)}`,
      "data-yaw": yawWorld.toFixed(4),
      transform: `translate(${f(x)} ${f(y)}) rotate(${f(yawWorld * DEG)})`,
    });
    el("rect", { x: f(-l / 2), y: f(-w / 2), width: f(l), height: f(w) }, group);
    el("line", { class: "heading", x1: 0, y1: 0, x2: f(l / 2), y2: 0 }, group);
    group.addEventListener("pointerdown", (event) => this.pointerDown(event, id, "move"));
    return group;
  }

  /** The current frame: camera pose (16 numbers) and its labels. */
  draw(T_world_cam, frameIndex, labels, selected) {
    for (const node of this.touched) {
      node.classList.remove("in-frame", "selected", "first", "second");
      for (const handle of node.querySelectorAll(".rotate-handle")) handle.remove();
    }
    this.touched = [];
    const layer = el("g", { id: "bev-frame-cars", "data-frame": frameIndex });
    const inFrame = new Set();
    for (const label of labels) {
      const [locationWorld, yawWorld] = boxToWorld(T_world_cam, label.location, label.rotation_y);
      const classes = ["current", `origin-${label.origin || "machine"}`];
      const rank = selected.indexOf(label.track_id);
      if (rank >= 0) classes.push("selected", rank === 0 ? "first" : "second");
      const node = this.carNode(label.track_id, locationWorld, yawWorld, label.dims, classes);
      if (rank === 0) this.addHandle(node, label.track_id, label.dims);
      layer.appendChild(node);
      inFrame.add(label.track_id);
      this.touch(label.track_id, "in-frame");
    }
    selected.forEach((id, rank) => {
      if (inFrame.has(id)) return; // selected where the map has it, not labelled here
      const ghost = this.touch(id, "selected", rank === 0 ? "first" : "second");
      if (ghost && rank === 0) this.addHandle(ghost, id, this.ghostDims(ghost));
    });
    this.svg.replaceChild(layer, this.current);
    this.current = layer;
    const [cx, cy] = screen(transformPoint(T_world_cam, [0, 0, 0]));
    const [fx, fy] = screen(transformPoint(T_world_cam, [0, 0, 15]));
    const heading = Math.atan2(fy - cy, fx - cx) * DEG + 90;
    this.cameraMark.setAttribute("transform", `translate(${f(cx)} ${f(cy)}) rotate(${f(heading)})`);
    this.center = [fx, fy];
    this.updateViewBox();
  }

  /** Adds ``classes`` to the map car ``id``'s node until the next draw; the node or null. */
  touch(id, ...classes) {
    const ghost = this.ghostById.get(id);
    if (!ghost) return null;
    ghost.classList.add(...classes);
    this.touched.push(ghost);
    return ghost;
  }

  ghostDims(node) {
    const rect = node.querySelector("rect");
    return [0, Number(rect.getAttribute("height")), Number(rect.getAttribute("width"))];
  }

  addHandle(node, id, dims) {
    const handle = el("circle", { class: "rotate-handle", cx: f(dims[2] / 2 + 1.2), cy: 0, r: 0.6 });
    handle.addEventListener("pointerdown", (event) => {
      event.stopPropagation();
      this.pointerDown(event, id, "rotate");
    });
    node.appendChild(handle);
  }

  updateViewBox() {
    const [width, height] = this.size;
    const spanY = (this.span * height) / width;
    const [x, y] = this.center;
    this.svg.setAttribute(
      "viewBox",
      `${f(x - this.span / 2)} ${f(y - spanY / 2)} ${f(this.span)} ${f(spanY)}`,
    );
  }

  pointerDown(event, id, mode) {
    if (event.button !== 0) return;
    event.stopPropagation();
    if (event.shiftKey) {
      this.handlers.onSelect(id, true);
      return;
    }
    this.handlers.onSelect(id, false); // redraws: the car's node is a new one
    const group =
      this.current.querySelector(`.bev-car[data-car="${id}"]`) || this.ghostById.get(id);
    if (!group) return;
    const [, x, y, deg] = /translate\(([-\d.e]+) ([-\d.e]+)\) rotate\(([-\d.e]+)\)/
      .exec(group.getAttribute("transform"))
      .map(Number);
    this.drag = {
      id, mode, group, x, y, deg,
      start: svgPoint(this.svg, event),
      moved: false,
      pointerId: event.pointerId,
    };
    this.svg.setPointerCapture(event.pointerId);
  }

  pointerMove(event) {
    const drag = this.drag;
    if (!drag) return;
    const p = svgPoint(this.svg, event);
    if (drag.mode === "move") {
      drag.dx = p.x - drag.start.x;
      drag.dy = p.y - drag.start.y;
      drag.moved = drag.moved || Math.hypot(drag.dx, drag.dy) > 0.05;
      drag.group.setAttribute(
        "transform",
        `translate(${f(drag.x + drag.dx)} ${f(drag.y + drag.dy)}) rotate(${f(drag.deg)})`,
      );
    } else {
      drag.angle = Math.atan2(p.y - drag.y, p.x - drag.x);
      drag.moved = true;
      drag.group.setAttribute(
        "transform",
        `translate(${f(drag.x)} ${f(drag.y)}) rotate(${f(drag.angle * DEG)})`,
      );
    }
  }

  pointerUp() {
    const drag = this.drag;
    this.cancelDrag();
    if (!drag || !drag.moved) return;
    if (drag.mode === "move") {
      // screen (x, −z) → world displacement [dx, 0, dz]
      this.handlers.onMove(drag.id, [drag.dx, 0, -drag.dy]);
    } else {
      // screen angle atan2(−dz, dx) is the world heading (rotation about y of (cos, 0, −sin))
      this.handlers.onRotate(drag.id, wrapAngle(drag.angle));
    }
  }

  cancelDrag() {
    if (this.drag && this.svg.hasPointerCapture(this.drag.pointerId)) {
      this.svg.releasePointerCapture(this.drag.pointerId);
    }
    this.drag = null;
  }
}
