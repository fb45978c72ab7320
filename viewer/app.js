// The viewer page: upload a cloud, run it through the /v1 jobs API (a points job, plus a
// mesh job of the same request when a mesh is asked for), follow stage and progress, then
// show input, output points and mesh in 3D with their numbers and downloads.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

import { parseCloudFile, parsePly } from "/viewer/clouds.js";
import { buildGrid, coefficientOfVariation, nearestSpacing, planeDistance, quantile } from "/viewer/geometry.js";

const MAX_INPUT_DRAWN = 200_000; // larger inputs are drawn from an evenly spaced subset
const MAX_INPUT_MEASURED = 300_000; // and their spacing CV is not measured in the page
const POLL_MS = 250;

const $ = (id) => document.getElementById(id);
const state = { key: "", file: null, input: null, output: null, mesh: null, offset: null, urls: [] };

// ---------------------------------------------------------------------------- API

function setMessage(text, error = false) {
  $("message").textContent = text;
  $("message").className = error ? "error" : "";
}

function setStatus(status) {
  document.body.dataset.status = status;
}

async function api(path, options = {}) {
  const headers = new Headers(options.headers || {});
  if (state.key) headers.set("Authorization", `Bearer ${state.key}`);
  for (let attempt = 0; ; attempt++) {
    const res = await fetch(path, { ...options, headers });
    if (res.ok) return res;
    const retry = Number(res.headers.get("Retry-After"));
    if ((res.status === 429 || res.status === 503) && retry && attempt < 5) {
      setMessage(`service busy: retrying in ${retry} s`);
      await new Promise((r) => setTimeout(r, retry * 1000));
      continue;
    }
    let message = res.statusText;
    try {
      message = (await res.json()).error.message;
    } catch {
      /* not the service's JSON error body */
    }
    throw new Error(`${res.status}: ${message}`);
  }
}

async function loadModelCard() {
  try {
    const card = await (await api("/v1/model")).json();
    $("model-name").textContent = card.name;
    const adaptive = card.modes?.adaptive?.available;
    const option = $("mode").querySelector('option[value="adaptive"]');
    option.disabled = !adaptive;
    option.textContent = adaptive ? "adaptive" : "adaptive (not available)";
    if (!adaptive && $("mode").value === "adaptive") $("mode").value = "uniform";
    setMessage("");
  } catch (err) {
    setMessage(err.message.startsWith("401") ? "this service wants an API key" : err.message, true);
  }
}

function jobRow(label) {
  const row = document.createElement("div");
  row.className = "job";
  row.innerHTML = '<div class="label"><span></span><span class="stage"></span></div><progress max="1" value="0"></progress>';
  row.querySelector("span").textContent = label;
  $("jobs").append(row);
  return (job) => {
    const stage = job.status === "running" && job.stage ? ` · ${job.stage}` : "";
    row.querySelector(".stage").textContent = `${job.status}${stage} ${Math.round(job.progress * 100)}%`;
    row.querySelector("progress").value = job.progress;
  };
}

async function runJob(form, label) {
  const show = jobRow(label);
  const job = await (await api("/v1/jobs", { method: "POST", body: form })).json();
  for (;;) {
    const now = await (await api(`/v1/jobs/${job.id}`)).json();
    show(now);
    if (now.status === "done") {
      const res = await api(`/v1/jobs/${job.id}/result`);
      return { job: now, bytes: await res.arrayBuffer() };
    }
    if (now.status === "failed") throw new Error(`${label} job failed: ${now.error?.message ?? "unknown error"}`);
    await new Promise((r) => setTimeout(r, POLL_MS));
  }
}

function requestForm(output) {
  const form = new FormData();
  form.append("file", state.file, state.file.name);
  const size = document.querySelector('input[name="size"]:checked').value;
  form.append(size, $(size).value);
  form.append("mode", $("mode").value);
  form.append("output", output);
  form.append("format", "ply");
  return form;
}

async function simplify(event) {
  event.preventDefault();
  if (!state.file) return;
  $("run").disabled = true;
  $("jobs").replaceChildren();
  setStatus("running");
  setMessage("working…");
  try {
    const wantMesh = $("mesh").checked;
    const jobs = [runJob(requestForm("points"), "points")];
    if (wantMesh) jobs.push(runJob(requestForm("mesh"), "mesh"));
    const [points, mesh] = await Promise.all(jobs);
    showResult(points, mesh ?? null);
    setStatus("done");
    setMessage("done");
  } catch (err) {
    setStatus("failed");
    setMessage(err.message, true);
  } finally {
    $("run").disabled = false;
  }
}

// ---------------------------------------------------------------------------- 3D view

const canvas = $("view");
const renderer = makeRenderer();

function makeRenderer() {
  try {
    // preserveDrawingBuffer keeps the last frame readable (screenshots, pixel checks)
    const r = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    r.setPixelRatio(window.devicePixelRatio);
    r.setClearColor(0xf4f5f7);
    return r;
  } catch (err) {
    $("empty").textContent = "This browser has no WebGL: no 3D view, but the jobs, numbers and downloads work.";
    return null;
  }
}
const scene = new THREE.Scene();
const camera = new THREE.PerspectiveCamera(40, 1, 0.001, 1000);
camera.up.set(0, 0, 1); // scans are mostly z-up
const controls = new OrbitControls(camera, canvas);
scene.add(new THREE.HemisphereLight(0xffffff, 0x445066, 1.6));
const sun = new THREE.DirectionalLight(0xffffff, 1.4);
sun.position.set(1, 1, 2);
scene.add(camera);
camera.add(sun); // the light follows the view
const layers = {};
const DISC = discTexture(); // round points instead of squares

function discTexture(size = 32) {
  const data = new Uint8Array(size * size * 4);
  for (let y = 0; y < size; y++) {
    for (let x = 0; x < size; x++) {
      const r = Math.hypot(x + 0.5 - size / 2, y + 0.5 - size / 2) / (size / 2);
      data.set([255, 255, 255, r <= 1 ? 255 : 0], (y * size + x) * 4);
    }
  }
  const texture = new THREE.DataTexture(data, size, size);
  texture.needsUpdate = true;
  return texture;
}
let radius = 1;

function render() {
  if (!renderer) return;
  const { clientWidth: w, clientHeight: h } = canvas;
  if (canvas.width !== Math.floor(w * renderer.getPixelRatio()) || canvas.height !== Math.floor(h * renderer.getPixelRatio())) {
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(h, 1);
    camera.updateProjectionMatrix();
  }
  renderer.render(scene, camera);
}
controls.addEventListener("change", render);
new ResizeObserver(render).observe(canvas);

function resetView() {
  camera.position.set(radius * 1.1, -radius * 1.6, radius * 1.1);
  camera.near = radius / 100;
  camera.far = radius * 100;
  camera.updateProjectionMatrix();
  controls.target.set(0, 0, 0);
  controls.update();
  render();
}

// a perceptual ramp (viridis-like: dark blue → green → yellow)
const RAMP = [[0.27, 0.0, 0.33], [0.23, 0.32, 0.55], [0.13, 0.57, 0.55], [0.37, 0.79, 0.38], [0.99, 0.91, 0.14]];
function ramp(t) {
  const x = Math.min(Math.max(t, 0), 1) * (RAMP.length - 1);
  const i = Math.min(Math.floor(x), RAMP.length - 2);
  const f = x - i;
  return RAMP[i].map((c, a) => c + (RAMP[i + 1][a] - c) * f);
}

function recentre(positions) {
  // float32 drawing loses precision far from the origin: draw relative to one offset
  const f = new Float32Array(positions.length);
  for (let i = 0; i < positions.length; i++) f[i] = positions[i] - state.offset[i % 3];
  return f;
}

function setOffset(positions) {
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < positions.length; i++) {
    lo[i % 3] = Math.min(lo[i % 3], positions[i]);
    hi[i % 3] = Math.max(hi[i % 3], positions[i]);
  }
  state.offset = lo.map((l, a) => (l + hi[a]) / 2);
  radius = Math.max(Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2, 1e-9);
}

function subsample(positions, max) {
  const n = positions.length / 3;
  if (n <= max) return positions;
  const out = new Float64Array(max * 3);
  for (let i = 0; i < max; i++) {
    const j = Math.floor((i * n) / max); // evenly over the file order, reproducible
    out.set(positions.subarray(j * 3, j * 3 + 3), i * 3);
  }
  return out;
}

function replaceLayer(name, object) {
  if (layers[name]) {
    scene.remove(layers[name]);
    layers[name].traverse((o) => {
      o.geometry?.dispose();
      o.material?.dispose();
    });
  }
  layers[name] = object;
  if (object) scene.add(object);
}

function pointSize(layer) {
  // about the layer's mean spacing, scaled by the slider (4 = ×1)
  const spacing = layer?.meanSpacing ?? (2.5 * radius) / Math.sqrt(Math.max(layer?.n ?? 2000, 1));
  return spacing * 0.8 * (Number($("point-size").value) / 4);
}

function outputColours() {
  const out = state.output;
  const mode = $("colour").value;
  const colours = new Float32Array(out.n * 3);
  let legend = "";
  if (mode === "plain") {
    for (let i = 0; i < out.n; i++) colours.set([0.17, 0.42, 0.84], i * 3);
  } else {
    const values = mode === "spacing" ? out.spacing : (out.saliency ??= planeDistance(out.grid, 12));
    const lo = quantile(values, 0.02), hi = Math.max(quantile(values, 0.98), lo + 1e-12);
    for (let i = 0; i < out.n; i++) colours.set(ramp((values[i] - lo) / (hi - lo)), i * 3);
    const unit = out.meanSpacing;
    const name = mode === "spacing" ? "nearest-neighbour spacing" : "saliency (distance to the plane of 12 neighbours)";
    const css = `linear-gradient(90deg, ${RAMP.map((c) => `rgb(${c.map((x) => Math.round(x * 255))})`).join(", ")})`;
    legend = `<div>${name}, × mean spacing</div><div class="ramp" style="background:${css}"></div>` +
      `<div class="ends"><span>${(lo / unit).toFixed(2)}</span><span>${(hi / unit).toFixed(2)}</span></div>`;
  }
  $("legend").innerHTML = legend;
  return colours;
}

function drawOutput() {
  if (!state.output) return;
  const geom = new THREE.BufferGeometry();
  geom.setAttribute("position", new THREE.BufferAttribute(state.output.drawn, 3));
  geom.setAttribute("color", new THREE.BufferAttribute(outputColours(), 3));
  const mat = new THREE.PointsMaterial({ size: pointSize(state.output), vertexColors: true, map: DISC, alphaTest: 0.5 });
  replaceLayer("output", new THREE.Points(geom, mat));
  layers.output.visible = $("show-output").checked;
}

function drawInput() {
  if (!state.input) return replaceLayer("input", null);
  const geom = new THREE.BufferGeometry();
  geom.setAttribute("position", new THREE.BufferAttribute(state.input.drawn, 3));
  const mat = new THREE.PointsMaterial({ size: pointSize(state.input) * 0.8, color: 0x8a909c, map: DISC, alphaTest: 0.5 });
  replaceLayer("input", new THREE.Points(geom, mat));
  layers.input.visible = $("show-input").checked;
}

function drawMesh() {
  if (!state.mesh) return replaceLayer("mesh", null);
  const geom = new THREE.BufferGeometry();
  geom.setAttribute("position", new THREE.BufferAttribute(state.mesh.drawn, 3));
  geom.setIndex(new THREE.BufferAttribute(state.mesh.faces, 1));
  geom.computeVertexNormals();
  const group = new THREE.Group();
  const surface = new THREE.MeshStandardMaterial({
    color: 0xd9dde6, roughness: 0.75, side: THREE.DoubleSide, flatShading: true,
    polygonOffset: true, polygonOffsetFactor: 1, polygonOffsetUnits: 1,
  });
  group.add(new THREE.Mesh(geom, surface));
  const edges = new THREE.LineSegments(new THREE.WireframeGeometry(geom), new THREE.LineBasicMaterial({ color: 0x4d5666 }));
  edges.name = "edges";
  edges.visible = $("show-edges").checked;
  group.add(edges);
  replaceLayer("mesh", group);
  group.visible = $("show-mesh").checked;
}

function redraw() {
  drawInput();
  drawOutput();
  drawMesh();
  render();
}

// ---------------------------------------------------------------------------- numbers

function fmt(n) {
  return n == null ? "–" : Number(n).toLocaleString("en-US");
}

function showNumbers(pointsJob, meshJob) {
  const summary = pointsJob.result;
  $("n-input").textContent = fmt(summary.input_points);
  $("n-output").textContent = fmt(summary.points);
  $("n-vertices").textContent = fmt(meshJob?.result.vertices);
  $("n-faces").textContent = fmt(meshJob?.result.faces);
  $("cv-output").textContent = state.output.cv.toFixed(3);
  $("cv-input").textContent = state.input?.cv != null ? state.input.cv.toFixed(3) : "–";
  const { total, ...stages } = (meshJob ?? pointsJob).result.timings ?? {};
  const rows = Object.entries(stages);
  if (total != null) rows.push(["pipeline total", total]); // the core's stages, not read/encode
  $("timings").replaceChildren(
    ...rows.map(([stage, s]) => {
      const tr = document.createElement("tr");
      tr.innerHTML = "<th></th><td></td>";
      tr.firstChild.textContent = stage;
      tr.lastChild.textContent = `${(s * 1000).toFixed(1)} ms`;
      return tr;
    }),
  );
  $("numbers").hidden = false;
}

function downloadLink(label, bytes, filename) {
  const url = URL.createObjectURL(new Blob([bytes], { type: "application/x-ply" }));
  state.urls.push(url);
  const a = document.createElement("a");
  a.href = url;
  a.download = filename;
  a.textContent = label;
  return a;
}

function measure(positions) {
  const grid = buildGrid(positions);
  const spacing = nearestSpacing(grid);
  let mean = 0;
  for (const s of spacing) mean += s;
  mean /= Math.max(spacing.length, 1);
  return { grid, spacing, meanSpacing: mean || 1, cv: coefficientOfVariation(spacing) };
}

function showResult(points, mesh) {
  const stem = state.file.name.replace(/\.[^.]*$/, "");
  const out = parsePly(points.bytes);
  if (!state.offset) setOffset(out.positions);
  const drawn = recentre(out.positions);
  state.output = { n: out.positions.length / 3, drawn, ...measure(drawn) };
  state.mesh = null;
  if (mesh) {
    const m = parsePly(mesh.bytes);
    state.mesh = { drawn: recentre(m.positions), faces: m.faces ?? new Uint32Array(0) };
  }
  for (const url of state.urls) URL.revokeObjectURL(url);
  state.urls = [];
  const links = [downloadLink("points (PLY)", points.bytes, `${stem}-points.ply`)];
  if (mesh) links.push(downloadLink("mesh (PLY)", mesh.bytes, `${stem}-mesh.ply`));
  $("downloads").replaceChildren(...links);
  showNumbers(points.job, mesh?.job);
  $("empty").hidden = renderer !== null;
  redraw();
  resetView();
}

// ---------------------------------------------------------------------------- input file

async function chooseFile(file) {
  if (!file) return;
  state.file = file;
  state.input = state.output = state.mesh = state.offset = null;
  $("numbers").hidden = true;
  $("jobs").replaceChildren();
  $("file-name").textContent = `${file.name} (${(file.size / 1e6).toFixed(2)} MB)`;
  $("run").disabled = false;
  setStatus("ready");
  let parsed = null;
  try {
    parsed = parseCloudFile(file.name, await file.arrayBuffer());
  } catch (err) {
    setMessage(`input not drawn (${err.message}); the service will still read it`);
  }
  if (parsed && parsed.positions.length) {
    setOffset(parsed.positions);
    const n = parsed.positions.length / 3;
    const drawn = recentre(subsample(parsed.positions, MAX_INPUT_DRAWN));
    const measured = n <= MAX_INPUT_MEASURED ? measure(recentre(parsed.positions)) : null;
    state.input = { n, drawn, cv: measured?.cv ?? null, meanSpacing: measured?.meanSpacing };
    $("file-name").textContent += ` · ${fmt(n)} points`;
    $("empty").hidden = renderer !== null;
  }
  redraw();
  resetView();
}

const drop = $("drop");
drop.addEventListener("click", (e) => {
  if (e.target === drop) $("file").click();
});
drop.addEventListener("keydown", (e) => {
  if (e.key === "Enter" || e.key === " ") $("file").click();
});
drop.addEventListener("dragover", (e) => {
  e.preventDefault();
  drop.classList.add("over");
});
drop.addEventListener("dragleave", () => drop.classList.remove("over"));
drop.addEventListener("drop", (e) => {
  e.preventDefault();
  drop.classList.remove("over");
  chooseFile(e.dataTransfer.files[0]);
});
// a file dropped beside the zone must not make the browser navigate away
window.addEventListener("dragover", (e) => e.preventDefault());
window.addEventListener("drop", (e) => e.preventDefault());
$("file").addEventListener("change", (e) => chooseFile(e.target.files[0]));

// ---------------------------------------------------------------------------- controls

$("form").addEventListener("submit", simplify);
$("key").addEventListener("input", (e) => {
  state.key = e.target.value.trim(); // kept in this page's memory only: never stored
});
$("key").addEventListener("change", loadModelCard);
for (const name of ["input", "output", "mesh"]) {
  $(`show-${name}`).addEventListener("change", (e) => {
    if (layers[name]) layers[name].visible = e.target.checked;
    render();
  });
}
$("show-edges").addEventListener("change", (e) => {
  const edges = layers.mesh?.getObjectByName("edges");
  if (edges) edges.visible = e.target.checked;
  render();
});
$("colour").addEventListener("change", () => {
  drawOutput();
  render();
});
$("point-size").addEventListener("input", () => {
  drawInput();
  drawOutput();
  render();
});
$("reset-view").addEventListener("click", resetView);

resetView();
loadModelCard();
window.pcsnetViewer = { state, render, camera, controls }; // for tests and the console
