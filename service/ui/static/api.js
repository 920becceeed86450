// Same-origin calls to the anatomap API with the bearer token (when one is set).
// Server-Sent Events are read with fetch + ReadableStream so the stream carries the
// Authorization header like every other call (EventSource cannot send headers).

const KEY = "anatomap.token";

export function token() {
  return sessionStorage.getItem(KEY) || "";
}

export function setToken(value) {
  if (value) sessionStorage.setItem(KEY, value);
  else sessionStorage.removeItem(KEY);
}

export class ApiError extends Error {
  constructor(status, detail, body) {
    super(detail);
    this.status = status;
    this.detail = detail;
    this.body = body;
  }
}

function headers(extra = {}) {
  const h = { ...extra };
  const t = token();
  if (t) h.Authorization = `Bearer ${t}`;
  return h;
}

async function failure(resp) {
  let body = null;
  let detail = `${resp.status} ${resp.statusText}`;
  try {
    body = await resp.json();
    if (body && typeof body.detail === "string") detail = body.detail;
  } catch {
    /* not JSON: keep the status line */
  }
  if (resp.status === 401) window.dispatchEvent(new CustomEvent("anatomap:unauthorized"));
  return new ApiError(resp.status, detail, body);
}

export async function request(method, path, { json, form, signal } = {}) {
  const init = { method, headers: headers(), signal };
  if (json !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(json);
  } else if (form !== undefined) {
    init.body = form;
  }
  const resp = await fetch(path, init);
  if (!resp.ok) throw await failure(resp);
  const type = resp.headers.get("Content-Type") || "";
  return type.includes("application/json") ? resp.json() : resp.text();
}

export const get = (path, opts) => request("GET", path, opts);

/** Fetch `path` with the token and hand it to the browser as a download. */
export async function download(path, filename) {
  const resp = await fetch(path, { headers: headers() });
  if (!resp.ok) throw await failure(resp);
  const url = URL.createObjectURL(await resp.blob());
  const a = document.createElement("a");
  a.href = url;
  a.download = filename;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
}

/** A blob: URL of `path`'s body (for a report opened in a frame). */
export async function blobUrl(path, type) {
  const resp = await fetch(path, { headers: headers() });
  if (!resp.ok) throw await failure(resp);
  const blob = new Blob([await resp.arrayBuffer()], { type });
  return URL.createObjectURL(blob);
}

/**
 * Follow an SSE stream: calls onEvent({id, event, data}) per event until the stream
 * ends (resolves) or `signal` aborts. A dropped connection is resumed with
 * Last-Event-ID (at most `retries` times in a row), as is a stream that closes while
 * `done()` is still false.
 */
export async function follow(path, onEvent, { signal, retries = 5, done = () => true } = {}) {
  let lastId = null;
  let failures = 0;
  for (;;) {
    const h = headers({ Accept: "text/event-stream" });
    if (lastId !== null) h["Last-Event-ID"] = lastId;
    let resp;
    try {
      resp = await fetch(path, { headers: h, signal });
    } catch (err) {
      if (signal && signal.aborted) return;
      if (++failures > retries) throw err;
      await new Promise((r) => setTimeout(r, 500 * failures));
      continue;
    }
    if (!resp.ok) throw await failure(resp);
    const reader = resp.body.getReader();
    const decoder = new TextDecoder();
    let buffer = "";
    let ended = false;
    try {
      for (;;) {
        const { value, done } = await reader.read();
        if (done) {
          ended = true;
          break;
        }
        failures = 0;
        buffer += decoder.decode(value, { stream: true });
        let cut;
        while ((cut = buffer.search(/\r?\n\r?\n/)) >= 0) {
          const block = buffer.slice(0, cut);
          buffer = buffer.slice(cut).replace(/^\r?\n\r?\n/, "");
          const ev = parseBlock(block);
          if (ev) {
            if (ev.id !== undefined) lastId = ev.id;
            onEvent(ev);
          }
        }
      }
    } catch (err) {
      if (signal && signal.aborted) return;
      if (++failures > retries) throw err;
    }
    if (ended && done()) return;
    if (ended && ++failures > retries) throw new Error("the event stream closed early");
  }
}

function parseBlock(block) {
  const ev = { event: "message" };
  const data = [];
  for (const line of block.split(/\r?\n/)) {
    if (!line || line.startsWith(":")) continue;
    const colon = line.indexOf(":");
    const name = colon < 0 ? line : line.slice(0, colon);
    let value = colon < 0 ? "" : line.slice(colon + 1);
    if (value.startsWith(" ")) value = value.slice(1);
    if (name === "data") data.push(value);
    else if (name === "event") ev.event = value;
    else if (name === "id") ev.id = value;
  }
  if (!data.length) return null;
  try {
    ev.data = JSON.parse(data.join("\n"));
  } catch {
    ev.data = data.join("\n");
  }
  return ev;
}

export function escapeHtml(text) {
  return String(text).replace(/[&<>"']/g, (c) => `&#${c.charCodeAt(0)};`);
}
