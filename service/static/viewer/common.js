// Shared by the viewer pages: the API key (session storage, sent as a header, never in a URL),
// API calls that turn problem+json answers into errors, a Server-Sent Events reader over
// fetch (EventSource cannot send headers), small DOM helpers.

const KEY = "ocm.apiKey";
const NO_KEY = "ocm.noKey"; // the user said the service runs without keys (OCM_AUTH=off)

export class ApiProblem extends Error {
  constructor(status, body) {
    super((body && (body.detail || body.title)) || `HTTP ${status}`);
    this.status = status;
    this.body = body || { status, title: `HTTP ${status}` };
  }
}

export function apiKey() {
  return sessionStorage.getItem(KEY);
}

export function forgetKey() {
  sessionStorage.removeItem(KEY);
  sessionStorage.removeItem(NO_KEY);
}

function headers(extra) {
  const h = new Headers(extra || {});
  const key = apiKey();
  if (key) h.set("Authorization", `Bearer ${key}`);
  return h;
}

async function problemOf(resp) {
  let body = null;
  try {
    body = await resp.json();
  } catch (e) {
    body = { status: resp.status, title: resp.statusText || `HTTP ${resp.status}` };
  }
  return new ApiProblem(resp.status, body);
}

// fetch an API path with the key (asked for first when there is none); a 401 asks again
export async function api(path, opts = {}) {
  if (!apiKey() && !sessionStorage.getItem(NO_KEY)) await askKey("API key:");
  for (let tries = 0; ; tries++) {
    const sent = apiKey();
    const resp = await fetch(path, { ...opts, headers: headers(opts.headers), cache: "no-cache" });
    if (resp.ok) return resp;
    if (resp.status === 401 && tries < 3) {
      forgetKey();
      await askKey(sent ? "That key was refused. API key:" : "API key:");
      continue;
    }
    throw await problemOf(resp);
  }
}

export async function apiJSON(path, opts) {
  return (await api(path, opts)).json();
}

let asking = null;

// a small form over the page; the key goes to session storage only
export function askKey(prompt) {
  if (asking) return asking;
  asking = new Promise((resolve) => {
    const form = document.createElement("form");
    form.id = "key-form";
    form.className = "key-form";
    form.innerHTML = `<label><span></span> <input name="key" type="password" autocomplete="off"
      placeholder="ocm_…"></label> <button type="submit">Use</button>
      <button type="button" class="link no-key">no key (auth off)</button>
      <p class="muted">Kept in this tab's session storage and sent as <code>Authorization: Bearer</code>.
      Make one with <code>ocm keys create --tenant NAME</code>.</p>`;
    form.querySelector("span").textContent = prompt;
    form.querySelector(".no-key").addEventListener("click", () => {
      sessionStorage.setItem(NO_KEY, "1");
      form.remove();
      asking = null;
      resolve(null);
    });
    form.addEventListener("submit", (ev) => {
      ev.preventDefault();
      const key = form.key.value.trim();
      if (!key) return;
      sessionStorage.setItem(KEY, key);
      form.remove();
      asking = null;
      showForget();
      resolve(key);
    });
    document.body.prepend(form);
    form.key.focus();
  });
  return asking;
}

export function showForget() {
  const b = document.getElementById("forget-key");
  if (!b) return;
  b.hidden = !apiKey() && !sessionStorage.getItem(NO_KEY);
  b.onclick = () => {
    forgetKey();
    location.reload();
  };
}

// Server-Sent Events over fetch (with the key header): calls onEvent(name, data) per event
// until the stream ends; resolves then. abort with the AbortSignal.
export async function followEvents(path, onEvent, signal) {
  const resp = await api(path, { signal, headers: { Accept: "text/event-stream" } });
  const reader = resp.body.pipeThrough(new TextDecoderStream()).getReader();
  let buf = "";
  let event = "message";
  let data = [];
  for (;;) {
    const { value, done } = await reader.read();
    if (done) break;
    buf += value;
    let nl;
    while ((nl = buf.search(/\r\n|\n|\r/)) >= 0) {
      const line = buf.slice(0, nl);
      buf = buf.slice(nl + (buf.startsWith("\r\n", nl) ? 2 : 1));
      if (line === "") {
        if (data.length) onEvent(event, data.join("\n"));
        event = "message";
        data = [];
      } else if (line.startsWith(":")) {
        continue; // a comment (keep-alive ping)
      } else {
        const i = line.indexOf(":");
        const field = i < 0 ? line : line.slice(0, i);
        const val = i < 0 ? "" : line.slice(i + 1).replace(/^ /, "");
        if (field === "event") event = val;
        else if (field === "data") data.push(val);
      }
    }
  }
}

export function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(e.dataset, v);
    else e.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children) if (c !== null && c !== undefined) e.append(c);
  return e;
}

// the problem document as the page's content (title, status, detail, code)
export function showProblem(err) {
  const box = document.getElementById("problem");
  const p = err instanceof ApiProblem ? err.body : { title: "Error", detail: String(err && err.message || err) };
  box.replaceChildren(
    el("h2", { text: `${p.status ? p.status + " " : ""}${p.title || "Error"}` }),
    el("p", { class: "detail", text: p.detail || "" }),
    p.code ? el("p", { class: "muted" }, "code ", el("code", { class: "code", text: p.code })) : null,
  );
  box.hidden = false;
  document.body.dataset.state = "problem";
}

export function fmtTime(iso) {
  if (!iso) return "";
  const d = new Date(iso);
  return isNaN(d) ? iso : d.toLocaleString(undefined, { dateStyle: "short", timeStyle: "medium" });
}

export const CHANGE_TYPES = ["moved", "added", "removed", "changed"];

export function summaryText(s) {
  if (!s) return "";
  const parts = CHANGE_TYPES.filter((k) => s[k]).map((k) => `${s[k]} ${k}`);
  return `${s.objects} object${s.objects === 1 ? "" : "s"}${parts.length ? ": " + parts.join(", ") : ""}`;
}
