// Frame images, fetched with the API key (an <img src> cannot carry it) and kept as Blobs in
// a small least-recently-used cache, each with its object URL; null marks a frame without an
// image (the bundle says which frames have one: those are never asked for).

export class ImageCache {
  constructor(api, sessionId, withImage, capacity = 96) {
    this.api = api;
    this.sessionId = sessionId;
    this.withImage = withImage; // the frame indices that have an image
    this.capacity = capacity;
    this.entries = new Map(); // frame index -> {blob, url} or null (no image)
    this.pending = new Map(); // frame index -> Promise
  }

  /** The cached entry now ({blob, url}, null for no image), or undefined when not fetched. */
  peek(index) {
    if (!this.withImage.has(index)) return null;
    if (!this.entries.has(index)) return undefined;
    const entry = this.entries.get(index);
    this.entries.delete(index); // most recently used last
    this.entries.set(index, entry);
    return entry;
  }

  /** The entry of frame ``index``, fetched once. */
  get(index) {
    const cached = this.peek(index);
    if (cached !== undefined) return Promise.resolve(cached);
    if (this.pending.has(index)) return this.pending.get(index);
    const promise = this.api
      .image(this.sessionId, index)
      .then((blob) => {
        const entry = blob ? { blob, url: URL.createObjectURL(blob) } : null;
        this.entries.set(index, entry);
        this.evict();
        return entry;
      })
      .finally(() => this.pending.delete(index));
    this.pending.set(index, promise);
    return promise;
  }

  evict() {
    while (this.entries.size > this.capacity) {
      const [oldest, entry] = this.entries.entries().next().value;
      this.entries.delete(oldest);
      if (entry) URL.revokeObjectURL(entry.url);
    }
  }

  clear() {
    for (const entry of this.entries.values()) if (entry) URL.revokeObjectURL(entry.url);
    this.entries.clear();
  }
}
