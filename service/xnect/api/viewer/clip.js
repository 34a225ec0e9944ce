// xnect clip page: an uploaded clip's motion (its GLB, GET /v1/clips/{id}/result?format=glb,
// read by three.js's GLTFLoader) played by an AnimationMixer beside the clip's own video, on
// one timeline.
//
// The picture: the stored video in a <video> when the browser can play its container and
// codec (WebM, MP4/H.264, Ogg); else (AVI/MJPEG, MPEG-4 Part 2, ...) the clip's frames as
// JPEGs, GET /v1/clips/{id}/frame/{n}.jpg, decoded by the worker. The time: while the video
// plays, its currentTime drives the mixer; else the timeline (frames, `fps` a second) does.
//
// Axes: the GLB's world frame (metres, Y up, the floor at y = 0, x to the left and z away
// from the real camera, which stands over the origin): the orbit camera starts behind the
// real one, so the figures face the way they do in the video.
import * as THREE from "three";
import { OrbitControls } from "./vendor/OrbitControls.js";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";

const params = new URLSearchParams(location.search);
const $ = (id) => document.getElementById(id);
const api = (path) => new URL(`../${path}`, document.baseURI); // the page is /viewer/clip
const store = window.sessionStorage;
const FRAME_WIDTH = 640; // px: the JPEG frames asked of the worker

function say(text) { $("message").textContent = text; }

// ---- the key and the clip's token (this tab only) ------------------------------------------
function remembered(name) { return store.getItem(`xnect.${name}`) ?? ""; }
function remember(name, value) {
  if (value) store.setItem(`xnect.${name}`, value); else store.removeItem(`xnect.${name}`);
}

function headers(token) {
  const h = {};
  const key = $("api-key").value.trim();
  if (key) h.Authorization = `Bearer ${key}`;
  if (token) h["X-Clip-Token"] = token;
  return h;
}

async function fetchOK(path, token, init = {}) {
  const r = await fetch(api(path), { ...init, headers: { ...headers(token), ...(init.headers ?? {}) } });
  if (!r.ok) {
    let detail = r.statusText;
    try { detail = (await r.json()).detail ?? detail; } catch (_) { /* not JSON */ }
    throw new Error(`${path}: HTTP ${r.status}: ${detail}`);
  }
  return r;
}

// ---- 3D scene ------------------------------------------------------------------------------
const container = $("view3d");
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
container.appendChild(renderer.domElement);
renderer.domElement.id = "canvas3d";
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x111418);
const camera = new THREE.PerspectiveCamera(50, 1, 0.05, 200);
const controls = new OrbitControls(camera, renderer.domElement);
camera.position.set(0, 3, -6);
controls.target.set(0, 1, 4);
controls.update();
scene.add(new THREE.HemisphereLight(0xffffff, 0x30343a, 1.6));
const sun = new THREE.DirectionalLight(0xffffff, 1.8);
sun.position.set(3, 8, -5);
scene.add(sun);
const grid = new THREE.GridHelper(20, 40, 0x3a4552, 0x252c34);
scene.add(grid);
const cameraMark = new THREE.AxesHelper(0.3); // the real camera, over the origin
scene.add(cameraMark);

function resize() {
  const w = container.clientWidth, h = container.clientHeight;
  renderer.setSize(w, h);
  camera.aspect = w / Math.max(h, 1);
  camera.updateProjectionMatrix();
}
new ResizeObserver(resize).observe(container);
resize();

// ---- the clip's motion ---------------------------------------------------------------------
let model = null; // { root, mixer, action, duration, people: [...] }
let fps = 30;
let frameCount = 0;

// Each person of the GLB: its armature `person_<id>` (the root node, whose extras give the
// first frame and frame count) and its mesh `person_<id>_body` (a root of its own).
function peopleOf(root) {
  const people = [];
  for (const node of root.children) {
    const m = /^person_(\d+)$/.exec(node.name);
    if (!m) continue;
    const id = Number(m[1]);
    const body = root.getObjectByName(`person_${id}_body`) ?? null;
    let color = "#cccccc";
    body?.traverse((o) => {
      if (o.isMesh) { o.frustumCulled = false; color = `#${o.material.color.getHexString()}`; }
    });
    const first = Number(node.userData.first_frame ?? 0);
    const frames = Number(node.userData.frames ?? frameCount);
    people.push({ id, armature: node, body, color, first, frames, shown: true });
  }
  return people.sort((a, b) => a.id - b.id);
}

// Frame the people: the box of every hips position over the clip (the translation channels),
// from the floor to a head above the highest hips, seen from behind the real camera.
function frameView(clip) {
  const box = new THREE.Box3();
  const p = new THREE.Vector3();
  for (const track of clip.tracks) {
    if (!track.name.endsWith(".position")) continue;
    for (let i = 0; i < track.values.length; i += 3) box.expandByPoint(p.fromArray(track.values, i));
  }
  if (box.isEmpty()) box.set(new THREE.Vector3(-1, 0, 2), new THREE.Vector3(1, 1, 4));
  box.min.y = 0;
  box.max.y += 0.9;
  const sphere = box.getBoundingSphere(new THREE.Sphere());
  const fov = THREE.MathUtils.degToRad(Math.min(camera.fov, camera.fov * camera.aspect));
  const dist = (Math.max(sphere.radius, 1) / Math.sin(fov / 2)) * 1.05;
  const dir = new THREE.Vector3(-0.25, 0.45, -0.85).normalize();
  controls.target.copy(sphere.center);
  camera.position.copy(sphere.center).addScaledVector(dir, dist);
  camera.far = Math.max(200, 4 * dist);
  camera.updateProjectionMatrix();
  grid.position.set(Math.round(sphere.center.x), 0, Math.round(sphere.center.z));
  controls.update();
}

async function loadModel(id, token) {
  const r = await fetchOK(`v1/clips/${encodeURIComponent(id)}/result?format=glb`, token);
  const gltf = await new GLTFLoader().parseAsync(await r.arrayBuffer(), "");
  const clip = gltf.animations.find((a) => a.name === "motion") ?? gltf.animations[0];
  if (!clip) throw new Error(`clip ${id}: the GLB has no animation`);
  if (gltf.scene.userData.fps > 0) fps = gltf.scene.userData.fps;
  const root = gltf.scene;
  const mixer = new THREE.AnimationMixer(root);
  const action = mixer.clipAction(clip);
  action.play();
  if (model) scene.remove(model.root);
  scene.add(root);
  model = { root, mixer, action, duration: clip.duration, people: peopleOf(root) };
  frameView(clip);
  listPeople();
}

function listPeople() {
  const ul = $("people");
  ul.innerHTML = "";
  for (const person of model.people) {
    const li = document.createElement("li");
    const box = document.createElement("input");
    box.type = "checkbox";
    box.checked = person.shown;
    box.id = `person-${person.id}`;
    box.addEventListener("change", () => { person.shown = box.checked; });
    const swatch = document.createElement("span");
    swatch.className = "swatch";
    swatch.style.background = person.color;
    const name = document.createElement("label");
    name.htmlFor = box.id;
    name.textContent = `person ${person.id}`;
    const span = document.createElement("small");
    span.textContent = `frames ${person.first}–${person.first + person.frames - 1}`;
    li.append(box, swatch, name, span);
    ul.appendChild(li);
  }
  $("people-count").textContent = String(model.people.length);
}

// The pose at `t` seconds; a person is drawn while shown and inside its own frames (before
// its first key three.js would hold its first pose, after its last its last one).
function pose(t) {
  if (!model) return;
  model.action.time = Math.min(Math.max(t, 0), model.duration);
  model.mixer.update(0);
  const frame = Math.round(t * fps);
  for (const p of model.people) {
    const inside = frame >= p.first && frame < p.first + p.frames;
    p.armature.visible = p.shown && inside;
    if (p.body) p.body.visible = p.shown && inside;
  }
}

// ---- the picture: the <video>, or the worker's JPEG frames ---------------------------------
const video = $("video");
const img = $("frame");
let mode = "none"; // "video" | "frames" | "none"
let pictureFrame = null; // the frame of the picture shown now (frames mode)
let wanted = null; // the frame the timeline wants shown (frames mode)
let fetching = false;
const frameUrls = new Map(); // frame → object URL of its JPEG (the last 300)
let videoUrl = null;

function note(text) {
  $("picture-note").textContent = text;
  $("picture-note").hidden = !text;
}

async function pictureMode(id, token) {
  // The container's type from the first bytes (a Range request: 206), and whether this
  // browser says it may play it; only then is the whole video fetched.
  const path = `v1/clips/${encodeURIComponent(id)}/video`;
  const head = await fetchOK(path, token, { headers: { Range: "bytes=0-63" } });
  const type = (head.headers.get("content-type") ?? "").split(";")[0];
  await head.arrayBuffer();
  if (type.startsWith("video/") && video.canPlayType(type) !== "") {
    const blob = await (await fetchOK(path, token)).blob();
    videoUrl = URL.createObjectURL(blob);
    video.src = videoUrl;
    const ok = await new Promise((done) => {
      video.addEventListener("loadeddata", () => done(true), { once: true });
      video.addEventListener("error", () => done(false), { once: true });
    });
    if (ok) {
      video.hidden = false;
      return "video";
    }
    video.removeAttribute("src");
    video.load();
    URL.revokeObjectURL(videoUrl);
    videoUrl = null;
  }
  img.hidden = false;
  note(`this clip's video (${type || "unknown type"}) cannot be played in the browser: ` +
       "showing its frames, decoded by the worker");
  return "frames";
}

async function showFrame(id, token, n) {
  wanted = n;
  if (fetching) return; // the frame in flight shows, then the latest wanted one
  fetching = true;
  try {
    while (wanted !== pictureFrame) {
      const k = wanted;
      let url = frameUrls.get(k);
      if (!url) {
        const r = await fetchOK(`v1/clips/${encodeURIComponent(id)}/frame/${k}.jpg?width=${FRAME_WIDTH}`, token);
        url = URL.createObjectURL(await r.blob());
        frameUrls.set(k, url);
        if (frameUrls.size > 300) {
          const [old, oldUrl] = frameUrls.entries().next().value;
          if (old !== k) { URL.revokeObjectURL(oldUrl); frameUrls.delete(old); }
        }
      }
      img.src = url;
      await img.decode();
      pictureFrame = k;
    }
  } catch (e) {
    say(String(e.message ?? e));
  } finally {
    fetching = false;
  }
}

// ---- the timeline --------------------------------------------------------------------------
let current = null; // { id, token }
let time = 0; // seconds
let playing = false; // frames mode's clock (the video keeps its own)
let lastTick = 0;
const seek = $("seek");
const endTime = () => Math.max(frameCount - 1, 0) / fps;
const frameAt = (t) => Math.min(Math.max(Math.round(t * fps), 0), Math.max(frameCount - 1, 0));

function setPlaying(on) {
  if (mode === "video") {
    if (on) { if (video.currentTime >= endTime()) video.currentTime = 0; video.play().catch((e) => say(String(e.message ?? e))); } else video.pause();
  } else {
    if (on && time >= endTime()) time = 0;
    playing = on;
    lastTick = performance.now();
  }
  $("play").textContent = on ? "❚❚" : "▶";
}

function seekTo(frame) {
  time = frame / fps;
  // a tenth of a millisecond past the frame's start: the video shows that frame, not the one before
  if (mode === "video") video.currentTime = time + 1e-4;
}

seek.addEventListener("input", () => seekTo(Number(seek.value)));
$("play").addEventListener("click", () => {
  const on = mode === "video" ? video.paused : !playing;
  setPlaying(on);
});
video.addEventListener("ended", () => { $("play").textContent = "▶"; });

function tick(now) {
  if (mode === "video" && !video.paused) {
    time = video.currentTime;
  } else if (playing) {
    time += (now - lastTick) / 1000;
    if (time >= endTime()) { time = endTime(); setPlaying(false); }
  }
  lastTick = now;
  if (model) {
    pose(time);
    const f = frameAt(time);
    if (document.activeElement !== seek || (mode === "video" && !video.paused)) seek.value = String(f);
    $("clock").textContent = `frame ${f} / ${frameCount} · ${time.toFixed(2)} s`;
    if (mode === "frames" && current && f !== wanted) showFrame(current.id, current.token, f);
  }
}

function animate(now) {
  requestAnimationFrame(animate);
  tick(now);
  controls.update();
  renderer.render(scene, camera);
}

// ---- the clip's status and its quality summary ---------------------------------------------
const fmt = (v) => (typeof v === "number" ? String(Number.isInteger(v) ? v : Number(v.toPrecision(3)))
  : typeof v === "boolean" ? (v ? "yes" : "no") : v === null || v === undefined ? "–" : String(v));
const scalar = (v) => v === null || ["number", "string", "boolean"].includes(typeof v);
const words = (k) => k.replace(/_/g, " ");

// `summary`, when the worker gives one: its scalars (and small objects of scalars, such as the
// floor) as a list, and its per-person entries (a list, or an object by id) as a table, one
// column a figure (seconds, FS, jitter, uncertain frames, ...).
function renderSummary(summary) {
  const section = $("quality"), out = $("summary");
  out.innerHTML = "";
  section.hidden = !summary || typeof summary !== "object";
  if (section.hidden) return;
  const dl = document.createElement("dl");
  let rows = null;
  for (const [key, value] of Object.entries(summary)) {
    if (scalar(value)) {
      dl.append(Object.assign(document.createElement("dt"), { textContent: words(key) }),
                Object.assign(document.createElement("dd"), { textContent: fmt(value) }));
    } else if (Array.isArray(value) || Object.values(value).every((v) => v && typeof v === "object")) {
      rows = Array.isArray(value) ? value : Object.entries(value).map(([id, v]) => ({ id, ...v }));
    } else {
      const text = Object.entries(value).filter(([, v]) => scalar(v))
        .map(([k, v]) => `${words(k)} ${fmt(v)}`).join(", ");
      dl.append(Object.assign(document.createElement("dt"), { textContent: words(key) }),
                Object.assign(document.createElement("dd"), { textContent: text }));
    }
  }
  out.appendChild(dl);
  if (rows && rows.length) {
    const cols = [...new Set(rows.flatMap((r) => Object.keys(r).filter((k) => scalar(r[k]))))];
    const table = document.createElement("table");
    const head = table.createTHead().insertRow();
    for (const c of cols) head.appendChild(Object.assign(document.createElement("th"), { textContent: words(c) }));
    const body = table.createTBody();
    for (const r of rows) {
      const tr = body.insertRow();
      for (const c of cols) tr.insertCell().textContent = fmt(r[c]);
    }
    out.appendChild(table);
  }
}

function showStatus(info) {
  $("state").textContent = info.state + (info.state === "running" ? ` ${Math.round(100 * info.progress)}%` : "");
  $("frames").textContent = info.frames_total ?? "–";
  $("video-fps").textContent = info.width ? `${info.width}×${info.height}, ${fmt(info.video_fps)} fps` : "–";
  if (info.people !== null && info.people !== undefined) $("people-count").textContent = String(info.people);
  renderSummary(info.summary);
}

async function waitDone(id, token, run) {
  for (;;) {
    const info = await (await fetchOK(`v1/clips/${encodeURIComponent(id)}`, token)).json();
    if (run !== openRun) return null;
    showStatus(info);
    if (info.state === "done") return info;
    if (info.state === "failed") throw new Error(`clip ${id} failed: ${info.reason}`);
    say(`clip ${id} is ${info.state}; the page goes on when it is done`);
    await new Promise((done) => setTimeout(done, 1000));
  }
}

// ---- opening a clip ------------------------------------------------------------------------
let openRun = 0;
let ready = false;

function reset() {
  ready = false;
  playing = false;
  video.pause();
  video.hidden = true;
  img.hidden = true;
  note("");
  if (videoUrl) { video.removeAttribute("src"); video.load(); URL.revokeObjectURL(videoUrl); videoUrl = null; }
  for (const url of frameUrls.values()) URL.revokeObjectURL(url);
  frameUrls.clear();
  pictureFrame = wanted = null;
  mode = "none";
  time = 0;
  if (model) { scene.remove(model.root); model = null; }
  $("people").innerHTML = '<li class="muted">–</li>';
  $("play").disabled = seek.disabled = true;
}

async function open() {
  const id = $("clip-id").value.trim();
  const token = $("clip-token").value.trim();
  if (!id) { say("choose a clip"); return; }
  remember("api_key", $("api-key").value.trim());
  remember(`clip_token.${id}`, token);
  // the secrets stay out of the address bar (and the history)
  history.replaceState(null, "", `?clip=${encodeURIComponent(id)}`);
  const run = ++openRun;
  reset();
  current = { id, token };
  listClips(); // again, with the key given now
  try {
    const info = await waitDone(id, token, run);
    if (!info) return;
    frameCount = info.frames_total ?? 0;
    fps = info.video_fps > 0 ? info.video_fps : 30;
    say(`loading clip ${id}…`);
    await loadModel(id, token);
    if (run !== openRun) return; // another clip was opened meanwhile
    mode = await pictureMode(id, token);
    if (run !== openRun) return;
    seek.max = String(Math.max(frameCount - 1, 0));
    seek.value = "0";
    seekTo(0);
    $("play").disabled = seek.disabled = false;
    ready = true;
    say(`clip ${id}: ${model.people.length} people, ${frameCount} frames at ${fmt(fps)} fps`);
  } catch (e) {
    say(String(e.message ?? e));
  }
}

async function listClips() {
  const ul = $("clips");
  try {
    const { clips } = await (await fetchOK("v1/clips")).json();
    ul.innerHTML = "";
    if (clips.length === 0) ul.innerHTML = '<li class="muted">no clip</li>';
    for (const c of clips) {
      const li = document.createElement("li");
      li.dataset.id = c.id;
      li.className = c.id === current?.id ? "active" : "";
      li.innerHTML = `${c.id}<small></small>`;
      li.querySelector("small").textContent =
        `${c.filename ?? "upload"} · ${c.state}${c.frames_total ? ` · ${c.frames_total} frames` : ""}`;
      li.addEventListener("click", () => {
        $("clip-id").value = c.id;
        $("clip-token").value = remembered(`clip_token.${c.id}`);
        if ($("clip-token").value) open();
        else say("paste the clip's token, then open");
      });
      ul.appendChild(li);
    }
  } catch (e) {
    ul.innerHTML = "";
    say(String(e.message ?? e));
  }
}

$("open-form").addEventListener("submit", (ev) => { ev.preventDefault(); open(); });
$("refresh").addEventListener("click", listClips);
$("api-key").value = params.get("api_key") ?? remembered("api_key");
$("clip-id").value = params.get("clip") ?? "";
$("clip-token").value = params.get("token") ?? remembered(`clip_token.${$("clip-id").value}`);
if (params.has("api_key") || params.has("token")) {
  remember("api_key", $("api-key").value.trim());
  if ($("clip-id").value) remember(`clip_token.${$("clip-id").value}`, $("clip-token").value);
  history.replaceState(null, "", $("clip-id").value ? `?clip=${encodeURIComponent($("clip-id").value)}` : location.pathname);
}

window.xnectClip = {
  scene, camera, controls, grid,
  ready: () => ready,
  mode: () => mode,
  time: () => time,
  fps: () => fps,
  // the frame the timeline is at, and the frame of the picture shown (video: its time)
  frame: () => frameAt(time),
  pictureFrame: () => (mode === "video" ? (video.seeking || video.readyState < 2 ? null : frameAt(video.currentTime)) : pictureFrame),
  people: () => (model ? model.people.map(({ id, color, first, frames, shown, armature }) =>
    ({ id, color, first, frames, shown, visible: armature.visible })) : []),
};
requestAnimationFrame(animate);
if ($("clip-id").value) open(); // which lists the clips too
else listClips();
