// The strip of the selected car's crops across its frames: each frame's image cut by the
// car's label bbox (a canvas each), at most MAX_CROPS frames spread over its run; the current
// frame's crop is marked, a click on a crop goes to its frame.

const MAX_CROPS = 24;
const CROP_HEIGHT = 64;

export class CropStrip {
  constructor(container, images, onPick) {
    this.container = container;
    this.images = images;
    this.onPick = onPick;
    this.key = null;
    this.token = 0;
  }

  /** The crops of car ``carId`` from ``labelsByFrame`` (Map index → labels), frame order. */
  show(carId, frameIndices, labelsByFrame, currentFrame) {
    const views = [];
    if (carId !== null && carId !== undefined) {
      for (const index of frameIndices) {
        const label = (labelsByFrame.get(index) || []).find((l) => l.track_id === carId);
        if (label) views.push({ index, bbox: label.bbox });
      }
    }
    const picked = spread(views, MAX_CROPS);
    const key = JSON.stringify([carId, picked]);
    if (key !== this.key) {
      this.key = key;
      this.render(carId, picked);
    }
    this.mark(currentFrame);
  }

  mark(currentFrame) {
    for (const node of this.container.querySelectorAll(".crop")) {
      node.classList.toggle("current", Number(node.dataset.frame) === currentFrame);
    }
  }

  render(carId, views) {
    const token = ++this.token;
    this.container.replaceChildren();
    this.container.dataset.car = carId ?? "";
    if (!views.length) {
      const empty = document.createElement("p");
      empty.className = "hint";
      empty.textContent = carId === null ? "Select a car to see its crops." : "No labels.";
      this.container.appendChild(empty);
      return;
    }
    for (const { index, bbox } of views) {
      const [x1, y1, x2, y2] = bbox;
      const w = Math.max(1, x2 - x1);
      const h = Math.max(1, y2 - y1);
      const figure = document.createElement("figure");
      figure.className = "crop";
      figure.dataset.frame = index;
      const canvas = document.createElement("canvas");
      canvas.height = CROP_HEIGHT;
      canvas.width = Math.max(8, Math.min(4 * CROP_HEIGHT, Math.round((CROP_HEIGHT * w) / h)));
      const caption = document.createElement("figcaption");
      caption.textContent = index;
      figure.append(canvas, caption);
      figure.addEventListener("click", () => this.onPick(index));
      this.container.appendChild(figure);
      this.images.get(index).then(async (entry) => {
        if (token !== this.token) return;
        if (!entry) {
          figure.classList.add("no-image");
          return;
        }
        const bitmap = await createImageBitmap(entry.blob, Math.round(x1), Math.round(y1),
          Math.round(w), Math.round(h));
        if (token !== this.token) return;
        canvas.getContext("2d").drawImage(bitmap, 0, 0, canvas.width, canvas.height);
        bitmap.close();
        figure.classList.add("drawn");
      }).catch(() => figure.classList.add("failed"));
    }
  }
}

/** At most ``n`` items of ``items``, evenly spread, first and last kept. */
function spread(items, n) {
  if (items.length <= n) return items;
  const out = [];
  for (let i = 0; i < n; i++) out.push(items[Math.round((i * (items.length - 1)) / (n - 1))]);
  return out;
}
