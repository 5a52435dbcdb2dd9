// The frame image with its labels drawn as SVG: each label's 3D box projected through P
// (edges cut at the near plane), its heading line (dashed where the map does not vouch for
// the heading), its car id, coloured by origin. Clicking a label selects its car; in add mode
// a drag draws a 2D box.

import { BOX_EDGES, boxCorners, frontPoint, project, projectEdges } from "./geometry.js";
import { el, f, svgPoint } from "./svg.js";

/** Whether the map vouches for a label's heading (alpha −10 is KITTI's "unknown"). */
export function headingVouched(label) {
  const extra = label.extra || {};
  return label.alpha !== -10 && extra.heading_vouched !== false;
}

export class ImageView {
  /**
   * @param {SVGSVGElement} svg
   * @param {{onSelect(carId, additive), onDrawBox(bbox)}} handlers
   */
  constructor(svg, handlers) {
    this.svg = svg;
    this.handlers = handlers;
    this.width = 0;
    this.height = 0;
    this.background = el("rect", { class: "no-image", x: 0, y: 0 }, svg);
    this.image = el("image", { id: "frame-image", x: 0, y: 0, preserveAspectRatio: "none" }, svg);
    this.layer = el("g", { id: "image-labels" }, svg);
    this.rubber = el("rect", { id: "draw-box", visibility: "hidden" }, svg);
    this.drawing = null;
    this.addMode = false;
    svg.addEventListener("pointerdown", (e) => this.pointerDown(e));
    svg.addEventListener("pointermove", (e) => this.pointerMove(e));
    svg.addEventListener("pointerup", (e) => this.pointerUp(e));
  }

  setCamera(width, height) {
    this.width = width;
    this.height = height;
    this.svg.setAttribute("viewBox", `0 0 ${width} ${height}`);
    for (const node of [this.background, this.image]) {
      node.setAttribute("width", width);
      node.setAttribute("height", height);
    }
  }

  /** Shows the image at ``url`` (null: no image; the camera-sized area stays empty). */
  setImage(url, frameIndex) {
    this.image.setAttribute("data-frame", frameIndex);
    if (url) {
      this.image.setAttribute("href", url);
      this.image.removeAttribute("visibility");
      this.svg.classList.remove("without-image");
    } else {
      this.image.removeAttribute("href");
      this.image.setAttribute("visibility", "hidden");
      this.svg.classList.add("without-image");
    }
  }

  setAddMode(on) {
    this.addMode = on;
    this.svg.classList.toggle("add-mode", on);
    if (!on) this.cancelDrawing();
  }

  /** Draws ``labels`` (LabelOut) of frame ``frameIndex``, through P (12 numbers): far to
   * near, so that a click where two overlap picks the nearer car. */
  draw(P, frameIndex, labels, selected) {
    const layer = el("g", { id: "image-labels", "data-frame": frameIndex });
    const order = [...labels].sort((a, b) => b.location[2] - a.location[2]);
    for (const label of order) layer.appendChild(this.drawLabel(P, frameIndex, label, selected));
    this.svg.replaceChild(layer, this.layer);
    this.layer = layer;
  }

  drawLabel(P, frameIndex, label, selected) {
    const id = label.track_id;
    const vouched = headingVouched(label);
    const origin = label.origin || "machine";
    const classes = ["label", `origin-${origin}`];
    if (!vouched) classes.push("unvouched");
    const rank = selected.indexOf(id);
    if (rank >= 0) classes.push("selected", rank === 0 ? "first" : "second");
    const group = el("g", {
      class: classes.join(" "),
      "data-car": id,
      "data-frame": frameIndex,
      "data-origin": origin,
      "data-vouched": vouched,
      "data-location": label.location.map((v) => v.toFixed(3)).join(","),
      "data-rotation-y": label.rotation_y.toFixed(4),
      "data-dims": label.dims.map((v) => v.toFixed(3)).join(","),
    });
    const [x1, y1, x2, y2] = label.bbox;
    el("rect", { class: "hit", x: f(x1), y: f(y1), width: f(x2 - x1), height: f(y2 - y1) }, group);
    const corners = boxCorners(label.dims, label.location, label.rotation_y);
    const d = projectEdges(P, corners, BOX_EDGES)
      .map(([a, b]) => `M${f(a[0])} ${f(a[1])}L${f(b[0])} ${f(b[1])}`)
      .join("");
    el("path", { class: "box", d }, group);
    const front = frontPoint(label.dims, label.location, label.rotation_y);
    const edges = projectEdges(P, [label.location, front], [[0, 1]]);
    if (edges.length) {
      const [a, b] = edges[0];
      el("line", { class: "heading", x1: f(a[0]), y1: f(a[1]), x2: f(b[0]), y2: f(b[1]) }, group);
    }
    const top = project(P, [label.location[0], label.location[1] - label.dims[0], label.location[2]]);
    const textX = top[2] > 0 ? top[0] : 0.5 * (x1 + x2);
    const text = el("text", { class: "car-id", x: f(textX), y: f(Math.max(10, y1 - 3)) }, group);
    text.textContent = `L${id}`;
    group.addEventListener("pointerdown", (event) => {
      if (this.addMode) return;
      event.stopPropagation();
      this.handlers.onSelect(id, event.shiftKey);
    });
    return group;
  }

  pointerDown(event) {
    if (!this.addMode || event.button !== 0) return;
    const p = this.clamp(svgPoint(this.svg, event));
    this.drawing = { x0: p.x, y0: p.y, x1: p.x, y1: p.y };
    this.svg.setPointerCapture(event.pointerId);
    this.showRubber();
  }

  pointerMove(event) {
    if (!this.drawing) return;
    const p = this.clamp(svgPoint(this.svg, event));
    this.drawing.x1 = p.x;
    this.drawing.y1 = p.y;
    this.showRubber();
  }

  pointerUp(event) {
    if (!this.drawing) return;
    const { x0, y0, x1, y1 } = this.drawing;
    this.cancelDrawing();
    if (this.svg.hasPointerCapture(event.pointerId)) this.svg.releasePointerCapture(event.pointerId);
    const bbox = [Math.min(x0, x1), Math.min(y0, y1), Math.max(x0, x1), Math.max(y0, y1)];
    if (bbox[2] - bbox[0] < 3 || bbox[3] - bbox[1] < 3) return; // a click, not a box
    this.handlers.onDrawBox(bbox);
  }

  cancelDrawing() {
    this.drawing = null;
    this.rubber.setAttribute("visibility", "hidden");
  }

  showRubber() {
    const { x0, y0, x1, y1 } = this.drawing;
    this.rubber.setAttribute("x", f(Math.min(x0, x1)));
    this.rubber.setAttribute("y", f(Math.min(y0, y1)));
    this.rubber.setAttribute("width", f(Math.abs(x1 - x0)));
    this.rubber.setAttribute("height", f(Math.abs(y1 - y0)));
    this.rubber.removeAttribute("visibility");
  }

  clamp(p) {
    return { x: Math.min(Math.max(p.x, 0), this.width), y: Math.min(Math.max(p.y, 0), this.height) };
  }
}
