// The service's API as the review page uses it: every request carries the tab's API key
// (Authorization: Bearer KEY, as service/api/deps.py reads it); errors become ApiError with
// the service's {"error": {"type", "field", "message"}} fields.

export class ApiError extends Error {
  constructor(status, body) {
    const error = (body && body.error) || {};
    super(error.message || `HTTP ${status}`);
    this.status = status;
    this.type = error.type || null;
    this.field = error.field || null;
    this.correction = error.correction || null; // a 409's conflicting correction
  }
}

export class Api {
  constructor(key, base = "/v1") {
    this.key = key;
    this.base = base;
  }

  async request(method, path, body) {
    const headers = { Authorization: `Bearer ${this.key}` };
    const init = { method, headers };
    if (body !== undefined) {
      headers["Content-Type"] = "application/json";
      init.body = JSON.stringify(body);
    }
    const response = await fetch(this.base + path, init);
    if (!response.ok) {
      let parsed = null;
      try {
        parsed = await response.json();
      } catch {
        parsed = null;
      }
      throw new ApiError(response.status, parsed);
    }
    return response;
  }

  async json(method, path, body) {
    return (await this.request(method, path, body)).json();
  }

  sessions() {
    return this.json("GET", "/sessions");
  }

  session(id) {
    return this.json("GET", `/sessions/${id}`);
  }

  /** The review bundle: camera, frames with poses, cars, reviewed ranges, corrections. */
  bundle(id) {
    return this.json("GET", `/sessions/${id}/review`);
  }

  /** Every frame's corrected labels (or frames first..last) in one answer. */
  labels(id, first, last) {
    const query = new URLSearchParams();
    if (first !== undefined) query.set("first", first);
    if (last !== undefined) query.set("last", last);
    const q = query.toString();
    return this.json("GET", `/sessions/${id}/labels${q ? `?${q}` : ""}`);
  }

  /** A frame's image as a Blob, or null when the frame has none (404). */
  async image(id, index) {
    try {
      return await (await this.request("GET", `/sessions/${id}/frames/${index}/image`)).blob();
    } catch (err) {
      if (err instanceof ApiError && err.status === 404) return null;
      throw err;
    }
  }

  correct(id, op) {
    return this.json("POST", `/sessions/${id}/corrections`, op);
  }

  undo(id, correctionId) {
    return this.json("DELETE", `/sessions/${id}/corrections/${correctionId}`);
  }
}
