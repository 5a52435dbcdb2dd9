// Small helpers to build SVG elements.

export const SVG_NS = "http://www.w3.org/2000/svg";

/** A new SVG element with attributes (null/undefined values left out). */
export function el(name, attrs = {}, parent = null) {
  const node = document.createElementNS(SVG_NS, name);
  for (const [key, value] of Object.entries(attrs)) {
    if (value !== null && value !== undefined) node.setAttribute(key, value);
  }
  if (parent) parent.appendChild(node);
  return node;
}

/** A point of a pointer event in the user coordinates of ``svg`` (its viewBox). */
export function svgPoint(svg, event) {
  const point = svg.createSVGPoint();
  point.x = event.clientX;
  point.y = event.clientY;
  const matrix = svg.getScreenCTM();
  return matrix ? point.matrixTransform(matrix.inverse()) : point;
}

/** A number with a few decimals, for attributes. */
export function f(x) {
  return Number.isFinite(x) ? Math.round(x * 100) / 100 : 0;
}
