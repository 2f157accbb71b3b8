// A job's 3D view: the scan as grey points (the worker's decimated preview), each changed
// object in its own colour with a box in its change type's colour, a legend by change type,
// moved objects between where they stood and where they stand (the object's 4x4), the
// object's JSON and files on click, a deep link per object (#object=3).

import * as THREE from "three";
import { PLYLoader } from "three/addons/loaders/PLYLoader.js";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import {
  ApiProblem, CHANGE_TYPES, api, apiJSON, el, followEvents, showForget, showProblem, summaryText,
} from "./common.js";

const FINAL = new Set(["succeeded", "failed", "cancelled"]);
const jobId = location.pathname.split("/")[3];
// box (and legend) colour of each change type
export const TYPE_COLORS = { moved: "#2f6fdf", added: "#1fa34a", removed: "#d8342c", changed: "#e08a00" };
const BG_POINT_PX = 2;
const OBJ_POINT_PX = 4;
const DRAG_POINTS = 50000; // scan points drawn while orbiting / panning / zooming

const $ = (sel) => document.querySelector(sel);
if (window.top !== window) document.body.classList.add("embedded"); // framed by a scene's page
const state = {
  job: null, result: null, objects: [], selected: null, motion: 1, background: "reference",
  previews: {}, showBoxes: true, showObserved: false, hiddenTypes: new Set(),
};

// the object's own colour: a shade of its change type's hue (moved blue, added green, removed
// red, changed orange), the k-th object of a type turned and lightened a little more
const TYPE_HUES = { moved: 218, added: 135, removed: 2, changed: 34 };
const HUE_STEPS = [0, -16, 16, -8, 8];
const LIGHT_STEPS = [0.47, 0.62, 0.34];

function objectColor(change, k) {
  const hue = (TYPE_HUES[change] ?? 280) + HUE_STEPS[k % HUE_STEPS.length];
  const light = LIGHT_STEPS[Math.floor(k / HUE_STEPS.length) % LIGHT_STEPS.length];
  const c = new THREE.Color();
  c.setHSL(((hue % 360) + 360) % 360 / 360, 0.82, light, THREE.SRGBColorSpace);
  return c;
}

function matrixFromRows(rows) {
  const m = new THREE.Matrix4();
  m.set(...rows.flat()); // Matrix4.set takes row-major arguments
  return m;
}

// how far the transform carries the reference-side centroid (m) and by how many degrees it turns
function motionOf(T, c) {
  const moved = c.clone().applyMatrix4(T);
  const e = T.elements; // column-major
  const trace = e[0] + e[5] + e[10];
  const deg = THREE.MathUtils.radToDeg(Math.acos(Math.min(1, Math.max(-1, (trace - 1) / 2))));
  return { metres: moved.distanceTo(c), degrees: deg };
}

// the motion at s in [0, 1]: turn about the centroid by slerp(I, R, s), carry it s of the way
function partialMotion(T, c, s) {
  const pos = new THREE.Vector3(), quat = new THREE.Quaternion(), scale = new THREE.Vector3();
  T.decompose(pos, quat, scale);
  const q = new THREE.Quaternion().slerp(quat, s);
  const dest = c.clone().applyMatrix4(T);
  const centre = c.clone().lerp(dest, s);
  const m = new THREE.Matrix4().makeTranslation(centre.x, centre.y, centre.z);
  m.multiply(new THREE.Matrix4().makeRotationFromQuaternion(q));
  m.multiply(new THREE.Matrix4().makeTranslation(-c.x, -c.y, -c.z));
  return m;
}

async function loadPLY(path) {
  const buf = await (await api(path)).arrayBuffer();
  return new PLYLoader().parse(buf);
}

// ---------------------------------------------------------------------------------------------
// scene

const canvas = $("#canvas");
let renderer, scene, camera, controls, upVec;
const bgMaterial = new THREE.PointsMaterial({ size: BG_POINT_PX, sizeAttenuation: false, vertexColors: true });
const bgGroup = new THREE.Group();
const objGroup = new THREE.Group();
let frameRequested = false;

let interacting = false;

// one redraw per animation frame; while the view is being dragged the scan is drawn from a
// prefix of its points (the previews are in random order: a prefix is a uniform subsample)
function render() {
  if (frameRequested) return;
  frameRequested = true;
  requestAnimationFrame(() => {
    frameRequested = false;
    lod(interacting);
    renderer.render(scene, camera);
  });
}

// SwiftShader (software WebGL) pays per fragment: while dragging, fewer and smaller points
function lod(dragging) {
  for (const p of Object.values(state.previews)) {
    if (p.points) p.points.geometry.setDrawRange(0, dragging ? DRAG_POINTS : Infinity);
  }
  bgMaterial.size = dragging ? 1 : BG_POINT_PX;
  for (const o of state.objects) o.material.size = (dragging ? 2 : OBJ_POINT_PX) + (state.selected === o ? 2 : 0);
}

function setupScene(up) {
  renderer = new THREE.WebGLRenderer({ canvas, antialias: false });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  scene = new THREE.Scene();
  scene.background = new THREE.Color(0xf4f5f7);
  upVec = up;
  camera = new THREE.PerspectiveCamera(50, 1, 0.01, 1000);
  camera.up.copy(up);
  controls = new OrbitControls(camera, canvas);
  controls.screenSpacePanning = true;
  controls.addEventListener("change", render);
  controls.addEventListener("start", () => { interacting = true; });
  controls.addEventListener("end", () => { interacting = false; render(); });
  scene.add(bgGroup, objGroup);
  const resize = () => {
    const r = canvas.parentElement.getBoundingClientRect();
    renderer.setSize(Math.max(1, r.width), Math.max(1, r.height), false);
    camera.aspect = Math.max(1, r.width) / Math.max(1, r.height);
    camera.updateProjectionMatrix();
    render();
  };
  new ResizeObserver(resize).observe(canvas.parentElement);
  resize();
}

function sceneBox() {
  const box = new THREE.Box3();
  for (const o of state.objects) box.union(o.box3World());
  const bg = state.previews[state.background];
  if (bg && bg.points) box.expandByObject(bg.points);
  if (box.isEmpty()) box.set(new THREE.Vector3(-1, -1, -1), new THREE.Vector3(1, 1, 1));
  return box;
}

// an oblique view of the whole scene (from the lower-left, above), or straight down (top)
function fitView(top = false) {
  const box = sceneBox();
  const centre = box.getCenter(new THREE.Vector3());
  const radius = Math.max(0.5, box.getSize(new THREE.Vector3()).length() / 2);
  const dist = radius / Math.sin(THREE.MathUtils.degToRad(camera.fov / 2)) * 1.05;
  const toUp = new THREE.Quaternion().setFromUnitVectors(new THREE.Vector3(0, 0, 1), upVec);
  const dir = top ? new THREE.Vector3(0, -1e-3, 1) : new THREE.Vector3(-0.45, -0.9, 1.1);
  dir.normalize().applyQuaternion(toUp);
  camera.near = dist / 200;
  camera.far = dist * 20;
  camera.updateProjectionMatrix();
  camera.position.copy(centre).addScaledVector(dir, dist);
  controls.target.copy(centre);
  controls.update();
  render();
}

function focusOn(o) {
  const c = o.box3World().getCenter(new THREE.Vector3());
  const delta = c.clone().sub(controls.target);
  controls.target.add(delta);
  camera.position.add(delta);
  controls.update();
  render();
}

// ---------------------------------------------------------------------------------------------
// objects

class SceneObject {
  constructor(entry, geoms, k) {
    this.entry = entry;
    this.id = entry.id;
    this.change = entry.change;
    this.color = objectColor(entry.change, k);
    this.group = new THREE.Group();
    this.group.matrixAutoUpdate = false;
    // drawn over the scan (no depth test): the changed objects stay visible through the room's walls
    this.material = new THREE.PointsMaterial({ size: OBJ_POINT_PX, sizeAttenuation: false, color: this.color,
      depthTest: false });
    // moved: its reference-side points carried by (part of) its transform; else the side it has now
    const shown = entry.change === "moved" ? (entry.reference ? "reference" : "rescan")
      : (entry.rescan ? "rescan" : "reference");
    this.side = shown;
    const geom = geoms[shown];
    if (geom) {
      this.points = new THREE.Points(geom, this.material);
      this.points.userData.object = this;
      this.group.add(this.points);
    }
    const info = entry[shown];
    this.box = new THREE.Box3(new THREE.Vector3(...info.bbox_min), new THREE.Vector3(...info.bbox_max));
    this.boxHelper = new THREE.Box3Helper(this.box, new THREE.Color(TYPE_COLORS[entry.change] || "#666"));
    this.boxHelper.material.depthTest = false;
    this.boxHelper.renderOrder = 2;
    if (this.points) this.points.renderOrder = 1;
    this.group.add(this.boxHelper);
    this.centroid = new THREE.Vector3(...info.centroid);
    if (entry.change === "moved" && entry.transform && shown === "reference") {
      this.T = matrixFromRows(entry.transform);
      this.motion = motionOf(this.T, this.centroid);
      if (geoms.rescan) {   // where the rescan saw it: compare with the transform's picture
        const pale = this.color.clone().lerp(new THREE.Color(1, 1, 1), 0.55);
        this.observed = new THREE.Points(geoms.rescan, new THREE.PointsMaterial({
          size: OBJ_POINT_PX - 1, sizeAttenuation: false, color: pale, depthTest: false }));
        this.observed.renderOrder = 1.5; // over the carried points (smaller: both stay visible)
        this.observed.visible = false;
      }
    }
    this.setMotion(1);
  }

  setMotion(s) {
    if (this.T) this.group.matrix.copy(partialMotion(this.T, this.centroid, s));
    this.group.matrixWorldNeedsUpdate = true;
    this.group.updateMatrixWorld(true);
  }

  box3World() {
    return this.box.clone().applyMatrix4(this.group.matrix);
  }

  setSelected(on) {
    this.boxHelper.material.color.set(on ? "#111111" : TYPE_COLORS[this.change] || "#666");
    this.material.size = on ? OBJ_POINT_PX + 2 : OBJ_POINT_PX;
  }

  updateVisibility() {
    this.group.visible = !state.hiddenTypes.has(this.change);
    if (this.observed) this.observed.visible = this.group.visible && state.showObserved;
    this.boxHelper.visible = state.showBoxes || state.selected === this;
  }
}

function colorHex(c) {
  return "#" + c.getHexString(THREE.SRGBColorSpace);
}

function motionText(o) {
  return o.motion ? `${o.motion.metres.toFixed(2)} m, ${o.motion.degrees.toFixed(1)} deg` : "";
}

function buildLegend() {
  const ul = $("#legend ul");
  ul.replaceChildren();
  for (const t of CHANGE_TYPES) {
    const n = state.objects.filter((o) => o.change === t).length;
    const box = el("input", { type: "checkbox", checked: true, "aria-label": `show ${t}` });
    box.addEventListener("change", () => {
      if (box.checked) state.hiddenTypes.delete(t); else state.hiddenTypes.add(t);
      state.objects.forEach((o) => o.updateVisibility());
      render();
    });
    const sw = el("span", { class: "swatch box" });
    sw.style.borderColor = TYPE_COLORS[t];
    ul.append(el("li", { dataset: { change: t, count: String(n) } },
      el("label", {}, box, sw, el("span", { class: "type", text: t }), el("span", { class: "count", text: String(n) }))));
  }
}

function buildList() {
  const ol = $("#objects ol");
  ol.replaceChildren();
  $("#objects .none").hidden = state.objects.length > 0;
  for (const o of state.objects) {
    const e = o.entry;
    const sw = el("span", { class: "swatch" });
    sw.style.background = colorHex(o.color);
    const pts = `${e.reference ? e.reference.num_points : 0}/${e.rescan ? e.rescan.num_points : 0}`;
    const li = el("li", {
      dataset: { id: String(o.id), change: o.change, color: colorHex(o.color), points: pts },
      tabindex: "0", role: "button",
    }, sw, el("span", { class: "oid", text: `#${o.id}` }), el("span", { class: `type ${o.change}`, text: o.change }),
    el("span", { class: "score", text: e.score != null ? e.score.toFixed(2) : "" }),
    el("span", { class: "pts muted", text: pts }), el("span", { class: "motion-amount", text: motionText(o) }));
    li.addEventListener("click", () => select(o, true));
    li.addEventListener("keydown", (ev) => { if (ev.key === "Enter") select(o, true); });
    o.li = li;
    ol.append(li);
  }
}

async function download(path) {
  const resp = await api(`/v1/jobs/${jobId}/files/${path}`);
  const url = URL.createObjectURL(await resp.blob());
  const a = el("a", { href: url, download: `${jobId.slice(0, 8)}-${path.replace(/\//g, "-")}` });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

function select(o, focus = false) {
  if (state.selected) state.selected.setSelected(false);
  state.selected = o;
  for (const x of state.objects) x.li.classList.toggle("selected", x === o);
  const d = $("#details");
  if (!o) {
    d.hidden = true;
    history.replaceState(null, "", location.pathname);
    state.objects.forEach((x) => x.updateVisibility());
    render();
    return;
  }
  o.setSelected(true);
  state.objects.forEach((x) => x.updateVisibility());
  d.hidden = false;
  d.querySelector(".oid").textContent = `#${o.id} · ${o.change}`;
  d.querySelector(".motion-text").textContent = o.motion ? `motion: ${motionText(o)}` : "";
  const files = d.querySelector(".files");
  files.replaceChildren();
  for (const side of ["reference", "rescan"]) {
    const s = o.entry[side];
    if (!s || !s.points) continue;
    files.append(el("button", { type: "button", class: "link file", dataset: { path: s.points },
      title: `GET /v1/jobs/${jobId}/files/${s.points}`, onclick: () => download(s.points).catch(showNotice),
      text: s.points }), " ");
  }
  d.querySelector(".json").textContent = JSON.stringify(o.entry, null, 2);
  o.li.scrollIntoView({ block: "nearest" });
  const want = `#object=${o.id}`;
  if (location.hash !== want) history.replaceState(null, "", want);
  if (focus) focusOn(o);
  render();
}

function selectFromHash(focus) {
  const m = /(?:^#|&)object=(\d+)/.exec(location.hash);
  if (!m) return;
  const o = state.objects.find((x) => x.id === Number(m[1]));
  if (o) select(o, focus);
  else showNotice(`No object ${m[1]} in this result.`);
}

function setMotion(s) {
  state.motion = s;
  for (const o of state.objects) o.setMotion(s);
  $("#moved-slider").value = String(s);
  $("#moved-toggle").textContent = s >= 0.5 ? "Show where they stood" : "Show where they stand";
  document.body.dataset.motion = String(s);
  render();
}

function showNotice(msg) {
  const n = $("#notice");
  n.textContent = msg instanceof Error ? msg.message : String(msg);
  n.hidden = false;
}

// ---------------------------------------------------------------------------------------------
// the scans (decimated previews made by the worker)

async function loadPreview(side) {
  if (state.previews[side]) return state.previews[side];
  const p = { points: null };
  state.previews[side] = p;
  try {
    const geom = await loadPLY(`/v1/jobs/${jobId}/preview/${side}`);
    p.points = new THREE.Points(geom, bgMaterial);
    p.count = geom.getAttribute("position").count;
  } catch (e) {
    if (e instanceof ApiProblem && e.status === 404) {
      showNotice(`No ${side} preview for this job (${e.body.code || "404"}): the objects are drawn alone.`);
    } else throw e;
  }
  return p;
}

async function setBackground(side) {
  state.background = side;
  bgGroup.clear();
  if (side !== "none") {
    const p = await loadPreview(side);
    if (p.points && state.background === side) bgGroup.add(p.points);
  }
  render();
}

// ---------------------------------------------------------------------------------------------

async function waitUntilFinal(job) {
  const bar = $("#progress");
  bar.hidden = false;
  const show = (j) => {
    const f = j.progress && j.progress.fraction != null ? j.progress.fraction : 0;
    bar.querySelector(".bar div").style.width = `${Math.round(100 * f)}%`;
    bar.querySelector("span").textContent = `${j.status}${j.progress && j.progress.stage ? " · " + j.progress.stage : ""} ${Math.round(100 * f)}%`;
    $("#job-status").textContent = j.status;
    $("#job-status").className = `status ${j.status}`;
  };
  show(job);
  document.body.dataset.state = "progress";
  let last = job;
  while (!FINAL.has(last.status)) {
    let deleted = false;
    await followEvents(`/v1/jobs/${jobId}/events`, (event, data) => {
      if (event === "job") { last = JSON.parse(data); show(last); }
      if (event === "deleted") deleted = true;
    }).catch((e) => { if (e instanceof ApiProblem) throw e; });   // a dropped stream is followed again
    if (deleted) throw new ApiProblem(404, { status: 404, title: "Not Found", detail: `The job ${jobId} was deleted.`, code: "not_found" });
    if (!FINAL.has(last.status)) {
      await new Promise((r) => setTimeout(r, 1000));
      last = await apiJSON(`/v1/jobs/${jobId}`);
      show(last);
    }
  }
  bar.hidden = true;
  return last;
}

const mark = (name) => performance.mark(`ocm:${name}`);

async function main() {
  mark("start");
  let job = await apiJSON(`/v1/jobs/${jobId}`);
  mark("job");
  showForget();
  $("#job-label").textContent = job.label || job.id.slice(0, 8);
  document.title = `${job.label || job.id.slice(0, 8)} · Objects Can Move`;
  if (!FINAL.has(job.status)) job = await waitUntilFinal(job);
  state.job = job;
  $("#job-status").textContent = job.status;
  $("#job-status").className = `status ${job.status}`;
  if (job.status !== "succeeded") {
    const err = job.error || {};
    throw new ApiProblem(409, { status: 409, title: `The job ${job.status}`, detail: err.message || `The job is ${job.status}; there is nothing to show.`, code: err.code || job.status });
  }
  // everything at once: the result, the reference preview and every object's points
  const resultP = apiJSON(`/v1/jobs/${jobId}/result`);
  const previewP = loadPreview("reference");
  const result = await resultP;
  mark("result");
  state.result = result;
  const geomPs = result.objects.map(async (e) => {
    const geoms = {};
    await Promise.all(["reference", "rescan"].map(async (side) => {
      if (e[side] && e[side].points) geoms[side] = await loadPLY(`/v1/jobs/${jobId}/files/${e[side].points}`);
    }));
    return geoms;
  });
  const geoms = await Promise.all(geomPs);
  mark("objects");
  const upv = result.inputs && result.inputs.up && Array.isArray(result.inputs.up.vector)
    ? new THREE.Vector3(...result.inputs.up.vector).normalize() : new THREE.Vector3(0, 0, 1);
  $("#layout").hidden = false;
  setupScene(upv);
  const nth = {};
  state.objects = result.objects.map((e, i) => new SceneObject(e, geoms[i], (nth[e.change] = (nth[e.change] ?? -1) + 1)));
  for (const o of state.objects) {
    objGroup.add(o.group);
    if (o.observed) objGroup.add(o.observed);
  }
  $("#observed-label").hidden = !state.objects.some((o) => o.observed);
  await previewP;
  mark("preview");
  await setBackground("reference");
  buildLegend();
  buildList();
  $("#motion-bar").hidden = !state.objects.some((o) => o.T);
  $("#job-label").textContent = `${job.label || job.id.slice(0, 8)} — ${summaryText(job.summary)}`;
  fitView();
  selectFromHash(true);
  wire();
  renderer.render(scene, camera);
  renderer.getContext().readPixels(0, 0, 1, 1, renderer.getContext().RGBA, renderer.getContext().UNSIGNED_BYTE,
    new Uint8Array(4)); // waits until the picture is complete
  mark("ready");
  // ms from the navigation's start until the first complete picture (bench/viewer.py reads it)
  document.body.dataset.readyMs = String(Math.round(performance.now()));
  document.body.dataset.state = "ready";
}

// for bench/viewer.py: the mean time of n full redraws (ms)
window.ocmViewer = {
  // orbit n animation frames, each drawn and read back (readPixels waits for the picture)
  frameMs(n = 20, readBack = true, dragging = true) {
    const gl = renderer.getContext();
    const px = new Uint8Array(4);
    return new Promise((resolve) => {
      let i = 0;
      const t = performance.now();
      const turn = new THREE.Quaternion().setFromAxisAngle(upVec, 0.02);
      const step = () => {
        // turned about the target as OrbitControls does, without its change event (a second render)
        camera.position.sub(controls.target).applyQuaternion(turn).add(controls.target);
        camera.lookAt(controls.target);
        lod(dragging);
        renderer.render(scene, camera);
        if (readBack) gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
        if (++i < n) requestAnimationFrame(step);
        else {
          lod(false);
          controls.update();
          resolve((performance.now() - t) / n);
        }
      };
      requestAnimationFrame(step);
    });
  },
  marks() {
    return Object.fromEntries(performance.getEntriesByType("mark").filter((m) => m.name.startsWith("ocm:"))
      .map((m) => [m.name.slice(4), Math.round(m.startTime)]));
  },
  background(side) {
    return setBackground(side);
  },
  points() {
    let n = 0;
    scene.traverse((o) => { if (o.isPoints && o.visible) n += o.geometry.getAttribute("position").count; });
    return n;
  },
};

function wire() {
  $("#reset-view").addEventListener("click", () => fitView(false));
  $("#top-view").addEventListener("click", () => fitView(true));
  $("#moved-slider").addEventListener("input", (ev) => setMotion(Number(ev.target.value)));
  $("#moved-toggle").addEventListener("click", () => setMotion(state.motion >= 0.5 ? 0 : 1));
  $("#background").addEventListener("change", (ev) => setBackground(ev.target.value).catch(showNotice));
  $("#show-observed").addEventListener("change", (ev) => {
    state.showObserved = ev.target.checked;
    state.objects.forEach((o) => o.updateVisibility());
    render();
  });
  $("#show-boxes").addEventListener("change", (ev) => {
    state.showBoxes = ev.target.checked;
    state.objects.forEach((o) => o.updateVisibility());
    render();
  });
  window.addEventListener("hashchange", () => selectFromHash(true));
  // a click (not a drag) on an object's points selects it; on nothing, clears the selection
  const ray = new THREE.Raycaster();
  let down = null;
  canvas.addEventListener("pointerdown", (ev) => { down = [ev.clientX, ev.clientY]; });
  canvas.addEventListener("pointerup", (ev) => {
    if (!down || Math.hypot(ev.clientX - down[0], ev.clientY - down[1]) > 4) return;
    const r = canvas.getBoundingClientRect();
    const ndc = new THREE.Vector2(((ev.clientX - r.left) / r.width) * 2 - 1, -((ev.clientY - r.top) / r.height) * 2 + 1);
    ray.setFromCamera(ndc, camera);
    // about 6 px at the target's distance
    const d = camera.position.distanceTo(controls.target);
    ray.params.Points.threshold = (6 / r.height) * 2 * d * Math.tan(THREE.MathUtils.degToRad(camera.fov / 2));
    const pickable = state.objects.filter((o) => o.points && o.group.visible).map((o) => o.points);
    const hit = ray.intersectObjects(pickable, false)[0];
    select(hit ? hit.object.userData.object : null);
  });
}

main().catch((e) => {
  $("#layout").hidden = true;
  $("#progress").hidden = true;
  showProblem(e);
});
