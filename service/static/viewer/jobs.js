// The job list: the caller's recent jobs (GET /v1/jobs), each with status, progress, summary
// and a link to its viewer; unfinished jobs are followed live by their events stream.

import { apiJSON, el, fmtTime, followEvents, showForget, showProblem, summaryText } from "./common.js";

const FINAL = new Set(["succeeded", "failed", "cancelled"]);
const MAX_STREAMS = 4; // a browser holds about 6 connections per host: leave room for the rest
const tbody = document.querySelector("#jobs tbody");
const rows = new Map(); // id -> <tr>
const streams = new Map(); // id -> AbortController
let cursor = null;

function progressCell(job) {
  const f = job.progress && job.progress.fraction != null ? job.progress.fraction : (job.status === "succeeded" ? 1 : 0);
  const stage = job.progress && job.progress.stage ? job.progress.stage : "";
  const bar = el("div", { class: "bar" }, el("div"));
  bar.firstChild.style.width = `${Math.round(100 * f)}%`;
  return el("td", { class: "progress" }, bar, el("span", { text: FINAL.has(job.status) ? "" : `${stage} ${Math.round(100 * f)}%` }));
}

function row(job) {
  const tr = el("tr", { dataset: { id: job.id, status: job.status } },
    el("td", {}, el("code", { text: job.id.slice(0, 8), title: job.id })),
    el("td", { class: "label", text: job.label || "" }),
    el("td", {}, el("span", { class: `status ${job.status}`, text: job.status })),
    progressCell(job),
    el("td", { class: "summary", text: job.status === "failed" && job.error ? `${job.error.code}: ${job.error.message}` : summaryText(job.summary) }),
    el("td", { class: "muted", text: fmtTime(job.created_at) }),
    el("td", {}, el("a", { href: `/v1/jobs/${job.id}/view`, class: "view-link", text: "view" }),
      job.scene ? " " : null,
      job.scene ? el("a", { href: `/v1/scenes/${job.scene.id}/view#visit=${job.scene.visit}`, class: "scene-link",
        text: `scene · visit ${job.scene.visit}` }) : null),
  );
  return tr;
}

function upsert(job, append) {
  const tr = row(job);
  const old = rows.get(job.id);
  if (old) old.replaceWith(tr);
  else if (append) tbody.append(tr);
  else tbody.prepend(tr);
  rows.set(job.id, tr);
  if (!FINAL.has(job.status)) follow(job.id);
}

function follow(id) {
  if (streams.has(id) || streams.size >= MAX_STREAMS) return;
  const ctl = new AbortController();
  streams.set(id, ctl);
  followEvents(`/v1/jobs/${id}/events`, (event, data) => {
    if (event === "job") upsert(JSON.parse(data), false);
    else if (event === "deleted") {
      const tr = rows.get(id);
      if (tr) tr.remove();
      rows.delete(id);
    }
  }, ctl.signal).catch(() => {}).finally(() => {
    streams.delete(id);
    // followed as far as it goes; another unfinished job may take its place
    for (const [jid, tr] of rows) if (!FINAL.has(tr.dataset.status)) follow(jid);
  });
}

async function load(more) {
  const q = new URLSearchParams({ limit: "25" });
  if (more && cursor) q.set("cursor", cursor);
  try {
    const page = await apiJSON(`/v1/jobs?${q}`);
    showForget();
    for (const job of page.items) upsert(job, true);
    cursor = page.next_cursor;
    document.getElementById("more").hidden = !cursor;
    document.getElementById("jobs").hidden = rows.size === 0;
    document.getElementById("empty").hidden = rows.size !== 0;
    document.body.dataset.state = "ready";
  } catch (e) {
    showProblem(e);
  }
}

async function refresh() {
  // newest first: jobs submitted since are put on top, the rows shown are brought up to date
  try {
    const page = await apiJSON("/v1/jobs?limit=25");
    for (const job of page.items.slice().reverse()) {
      const old = rows.get(job.id);
      if (!old || old.dataset.status !== job.status || !FINAL.has(job.status)) upsert(job, false);
    }
    document.getElementById("jobs").hidden = rows.size === 0;
    document.getElementById("empty").hidden = rows.size !== 0;
  } catch (e) {
    showProblem(e);
  }
}

// the caller's scenes (each a timeline of revisits)
async function loadScenes() {
  try {
    const page = await apiJSON("/v1/scenes?limit=25");
    const tb = document.querySelector("#scenes tbody");
    tb.replaceChildren(...page.items.map((sc) => el("tr", { dataset: { id: sc.id } },
      el("td", {}, el("code", { text: sc.id.slice(0, 8), title: sc.id })),
      el("td", { class: "label", text: sc.label || "" }),
      el("td", { class: "revisits", text: String(sc.revisits) }),
      el("td", { class: "muted", text: sc.reference.visit ? `revisit ${sc.reference.visit}` : "uploaded" }),
      el("td", { class: "muted", text: fmtTime(sc.created_at) }),
      el("td", {}, el("a", { href: `/v1/scenes/${sc.id}/view`, class: "scene-view-link", text: "timeline" })))));
    document.getElementById("scenes").hidden = page.items.length === 0;
  } catch (e) {
    showProblem(e);
  }
}

document.getElementById("refresh").addEventListener("click", () => { refresh(); loadScenes(); });
document.getElementById("more").addEventListener("click", () => load(true));
setInterval(() => { if (!document.hidden) refresh(); }, 10000);
load(false).then(loadScenes);
