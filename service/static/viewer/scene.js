// A scene: its revisits on a timeline (the reference first, then each visit with its status and
// summary), the selected visit's 3D view (the job viewer, framed), the scene's tracked objects
// with their moves. #visit=3 selects a visit; unfinished visits are followed by their events.

import { apiJSON, el, fmtTime, followEvents, showForget, showProblem } from "./common.js";

const FINAL = new Set(["succeeded", "failed", "cancelled"]);
const sceneId = location.pathname.split("/")[3];
const $ = (sel) => document.querySelector(sel);
const state = { scene: null, visits: [], tracks: null, selected: null, followed: new Set() };

function counts(s) {
  if (!s) return "";
  return ["moved", "added", "removed", "changed"].filter((k) => s[k]).map((k) => `${s[k]} ${k}`).join(", ") || "no change";
}

function renderTimeline() {
  const ol = $("#timeline ol");
  const ref = state.scene.reference;
  const items = [el("li", { class: "visit reference", dataset: { visit: "0" } },
    el("span", { class: "n", text: "reference" }),
    el("span", { class: "muted", text: ref.visit ? `revisit ${ref.visit} promoted` : fmtTime(state.scene.created_at) }))];
  for (const v of state.visits) {
    const li = el("li", { class: `visit ${v.status}`, dataset: { visit: String(v.visit), status: v.status, job: v.job.id },
      tabindex: "0", role: "button" },
    el("span", { class: "n", text: `visit ${v.visit}` }),
    el("span", { class: `status ${v.status}`, text: v.status }),
    el("span", { class: "summary", text: v.status === "succeeded" ? counts(v.summary) : (v.job.progress && v.job.progress.stage) || "" }),
    el("span", { class: "muted", text: `${fmtTime(v.job.created_at)}${v.compare_to === "previous" ? ` · vs visit ${v.baseline_visit}` : ""}` }));
    li.classList.toggle("selected", state.selected === v.visit);
    li.addEventListener("click", () => select(v.visit));
    li.addEventListener("keydown", (ev) => { if (ev.key === "Enter") select(v.visit); });
    items.push(li);
    if (!FINAL.has(v.status)) follow(v);
  }
  ol.replaceChildren(...items);
}

function renderTracks() {
  const ol = $("#tracks ol");
  const items = (state.tracks && state.tracks.items) || [];
  $("#tracks .none").hidden = items.length > 0;
  ol.replaceChildren(...items.map((o) => {
    const at = o.states.find((s) => s.visit === state.selected && s.source === "observed");
    const li = el("li", { dataset: { track: String(o.id), moves: String(o.moves) }, class: at ? "here" : "" },
      el("span", { class: "oid", text: `#${o.id}` }),
      el("span", { text: `${o.moves} move${o.moves === 1 ? "" : "s"}` }),
      el("span", { class: "events" }, ...o.states.map((s) => el("span", {
        class: `event ${s.event}`, title: `visit ${s.visit}: ${s.event}${s.motion_since_previous ? ` ${s.motion_since_previous.distance_m.toFixed(2)} m, ${s.motion_since_previous.rotation_deg.toFixed(1)} deg` : ""}`,
        text: s.event === "unchanged" || s.event === "absent" ? "·" : s.event[0] }))));
    if (at && at.object_id != null) {
      li.addEventListener("click", () => {
        const f = $("#visit-view");
        f.contentWindow.location.hash = `object=${at.object_id}`;
      });
    }
    return li;
  }));
}

function select(visit) {
  const v = state.visits.find((x) => x.visit === visit);
  state.selected = visit;
  const f = $("#visit-view");
  if (v) {   // the job viewer shows a running visit's progress and a failed one's error too
    const src = `/v1/jobs/${v.job.id}/view`;
    if (!f.src.endsWith(src)) f.src = src;
    f.hidden = false;
    $("#no-visit").hidden = true;
  } else {
    f.hidden = true;
    $("#no-visit").hidden = false;
  }
  if (v) history.replaceState(null, "", `#visit=${visit}`);
  renderTimeline();
  renderTracks();
}

function follow(v) {
  if (state.followed.has(v.job.id) || state.followed.size >= 4) return;
  state.followed.add(v.job.id);
  followEvents(`/v1/jobs/${v.job.id}/events`, (event, data) => {
    if (event !== "job") return;
    const job = JSON.parse(data);
    v.job = job;
    v.status = job.status;
    v.summary = job.summary;
    renderTimeline();
  }).catch(() => {}).finally(async () => {
    state.followed.delete(v.job.id);
    if (v.status === "succeeded") {   // the tracks now hold this visit
      state.tracks = await apiJSON(`/v1/scenes/${sceneId}/objects`).catch(() => state.tracks);
      renderTracks();
    }
  });
}

async function main() {
  state.scene = await apiJSON(`/v1/scenes/${sceneId}`);
  showForget();
  const [history, tracks] = await Promise.all([apiJSON(`/v1/scenes/${sceneId}/history`),
    apiJSON(`/v1/scenes/${sceneId}/objects`)]);
  state.visits = history.items;
  state.tracks = tracks;
  $("#scene-label").textContent = state.scene.label || sceneId.slice(0, 8);
  document.title = `${state.scene.label || sceneId.slice(0, 8)} · Objects Can Move`;
  $("#scene").hidden = false;
  const m = /visit=(\d+)/.exec(location.hash);
  const done = state.visits.filter((v) => v.status === "succeeded");
  const want = m ? Number(m[1]) : (done.length ? done[done.length - 1].visit : (state.visits.length ? state.visits[state.visits.length - 1].visit : null));
  select(want);
  window.addEventListener("hashchange", () => {
    const h = /visit=(\d+)/.exec(location.hash);
    if (h && Number(h[1]) !== state.selected) select(Number(h[1]));
  });
  document.body.dataset.state = "ready";
}

main().catch((e) => {
  $("#scene").hidden = true;
  showProblem(e);
});
