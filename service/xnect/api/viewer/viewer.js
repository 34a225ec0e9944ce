// xnect live viewer: lists sessions, reads one session's results over its WebSocket (JSON
// mode) and draws the skeletons in 3D (three.js, orbit camera) and in 2D (image pixels), over
// the session's last processed frame (GET …/frame.jpg, a few times a second) when asked.
//
// Axes: results are in the camera frame (x right, y down, z forward, metres). three.js is
// right-handed with y up, so we draw (x, -y, -z): the scene's camera starts where the real
// camera was, looking down -z at the people.
import * as THREE from "three";
import { OrbitControls } from "./vendor/OrbitControls.js";

const params = new URLSearchParams(location.search);
const apiKey = params.get("api_key");
const $ = (id) => document.getElementById(id);
const api = (path) => new URL(path, document.baseURI);
// One colour per id: hues a golden angle apart (no two nearby ids share a colour; ids 24
// apart differ in lightness too), so a crowd of 20+ stays apart.
function colorOf(id, index) {
  const n = Math.abs(id ?? index) >>> 0;
  const hue = ((n * 137.508) % 360) / 360;
  const light = Math.floor(n / 24) % 2 ? 0.5 : 0.62;
  return new THREE.Color().setHSL(hue, 0.75, light).getHex();
}

async function getJSON(path) {
  const headers = apiKey ? { Authorization: `Bearer ${apiKey}` } : {};
  const r = await fetch(api(path), { headers });
  if (!r.ok) {
    let detail = r.statusText;
    try { detail = (await r.json()).detail ?? detail; } catch (_) { /* not JSON */ }
    throw new Error(`${path}: HTTP ${r.status}: ${detail}`);
  }
  return r.json();
}

function say(text) { $("message").textContent = text; }

// ---- skeleton ------------------------------------------------------------------------------
let skeleton = { names: [], parents: [] };

async function loadSkeleton() {
  const s = await getJSON("v1/skeleton");
  const names = s.joints.map((j) => j.name);
  skeleton = { names, parents: s.joints.map((j) => (j.parent === null ? -1 : names.indexOf(j.parent))) };
}

// ---- 3D scene ------------------------------------------------------------------------------
const container = $("view3d");
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
container.appendChild(renderer.domElement);
renderer.domElement.id = "canvas3d";
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x111418);
const camera = new THREE.PerspectiveCamera(55, 1, 0.05, 100);
camera.position.set(0, 0, 0.01);
const controls = new OrbitControls(camera, renderer.domElement);
controls.target.set(0, 0, -3);
camera.position.set(1.5, 1.0, 1.5);
controls.update();
scene.add(new THREE.AmbientLight(0xffffff, 1.2));
const grid = new THREE.GridHelper(10, 20, 0x3a4552, 0x252c34);
grid.position.set(0, -1.0, -4);
scene.add(grid);
const cameraMark = new THREE.AxesHelper(0.3); // the real camera (at its height on the floor)
scene.add(cameraMark);
const people = new THREE.Group();
scene.add(people);
const jointGeometry = new THREE.SphereGeometry(0.025, 10, 8);

function resize() {
  const w = container.clientWidth, h = container.clientHeight;
  renderer.setSize(w, h);
  camera.aspect = w / Math.max(h, 1);
  // The 2D inset covers the bottom right: centre the 3D view up and to the left of it.
  camera.setViewOffset(w, h, 0.14 * w, 0.12 * h, w, h);
  camera.updateProjectionMatrix();
}
window.addEventListener("resize", resize);
resize();

function label(text, color) {
  const c = document.createElement("canvas");
  c.width = 128; c.height = 64;
  const g = c.getContext("2d");
  g.font = "bold 44px sans-serif";
  g.fillStyle = "#" + color.toString(16).padStart(6, "0");
  g.textAlign = "center";
  g.fillText(text, 64, 48);
  const sprite = new THREE.Sprite(new THREE.SpriteMaterial({ map: new THREE.CanvasTexture(c), depthTest: false }));
  sprite.scale.set(0.4, 0.2, 1);
  return sprite;
}

// The floor, once the server knows it (given, or found from the people's feet).
let lastFloor = null;
function floorKnown(result) {
  return result.floor && (result.floor.source === "given" || result.floor.confidence >= 0.5);
}

function placed(person, index, result) {
  // (J, 3) in scene coordinates (three.js: y up, the view looking along -z). With the floor
  // known, the world frame on it (x left, y up, z away from the camera: scene (-x, y, -z),
  // the floor at y = 0); else the camera frame (scene (x, -y, -z), the camera at the
  // origin). Root-relative people (no Stage III) get a nominal depth of 3 m and their 2D
  // pelvis position for x, so several are not drawn on top of each other.
  if (floorKnown(result) && person.world_joints_3d) {
    return person.world_joints_3d.map(([x, y, z]) => new THREE.Vector3(-x, y, -z));
  }
  const j3 = person.joints_3d;
  let off = [0, 0, 0];
  if (person.root_relative) {
    const f = result.width / (2 * Math.tan((60 * Math.PI) / 360));
    const [u, v] = person.joints_2d[0] ?? [result.width / 2, result.height / 2];
    off = [((u - result.width / 2) / f) * 3, ((v - result.height / 2) / f) * 3, 3];
  }
  return j3.map(([x, y, z]) => new THREE.Vector3(x + off[0], -(y + off[1]), -(z + off[2])));
}

function drawPeople3d(result) {
  for (const child of [...people.children]) {
    people.remove(child);
    child.traverse((o) => { if (o.geometry && o.geometry !== jointGeometry) o.geometry.dispose(); });
  }
  result.people.forEach((person, index) => {
    const color = colorOf(person.id, index);
    const pts = placed(person, index, result);
    const group = new THREE.Group();
    const segments = [];
    skeleton.parents.forEach((p, j) => {
      if (p >= 0 && pts[j] && pts[p]) segments.push(pts[p], pts[j]);
    });
    const lines = new THREE.LineSegments(
      new THREE.BufferGeometry().setFromPoints(segments),
      new THREE.LineBasicMaterial({ color }),
    );
    group.add(lines);
    const material = new THREE.MeshBasicMaterial({ color });
    const joints = new THREE.InstancedMesh(jointGeometry, material, pts.length);
    const m = new THREE.Matrix4();
    pts.forEach((p, j) => { m.makeTranslation(p.x, p.y, p.z); joints.setMatrixAt(j, m); });
    group.add(joints);
    const head = pts[skeleton.names.indexOf("head")] ?? pts[0];
    const tag = label(person.id === null || person.id === undefined ? "?" : String(person.id), color);
    tag.position.set(head.x, head.y + 0.3, head.z);
    group.add(tag);
    people.add(group);
  });
}

// Follow the people (the orbit target glides to their centroid) until the user orbits.
let follow = true;
let framed = false;
controls.addEventListener("start", () => { follow = false; });

// Whether the whole sphere lies inside the current view.
function sees(sphere) {
  camera.updateMatrixWorld();
  const frustum = new THREE.Frustum().setFromProjectionMatrix(
    new THREE.Matrix4().multiplyMatrices(camera.projectionMatrix, camera.matrixWorldInverse));
  return frustum.planes.every((plane) => plane.distanceToPoint(sphere.center) >= sphere.radius);
}

// Frame every person: the view looks at the centre of the sphere around all joints, from
// far enough for the sphere to fit the field of view. It glides there as people move, and
// jumps there when someone would be off screen (a person walking in at the edge).
function frameView(result) {
  if (result.people.length === 0 || (!follow && framed)) return;
  const all = [];
  let floor = Infinity;
  result.people.forEach((p, i) => {
    for (const q of placed(p, i, result)) { all.push(q); floor = Math.min(floor, q.y); }
  });
  const sphere = new THREE.Sphere().setFromPoints(all);
  const fov = THREE.MathUtils.degToRad(Math.min(camera.fov, camera.fov * camera.aspect));
  const dist = Math.max(sphere.radius, 0.8) / Math.sin(fov / 2) * 1.15;
  const dir = new THREE.Vector3(0.45, 0.3, 0.85).normalize();
  const goal = sphere.center.clone().addScaledVector(dir, dist);
  camera.far = Math.max(100, dist + 4 * sphere.radius);
  camera.updateProjectionMatrix();
  if (!framed || !sees(sphere)) {
    controls.target.copy(sphere.center);
    camera.position.copy(goal);
    framed = true;
  } else {
    controls.target.lerp(sphere.center, 0.2);
    camera.position.lerp(goal, 0.2);
  }
  grid.position.set(controls.target.x, floorKnown(result) ? 0 : floor, controls.target.z);
  if (floorKnown(result)) cameraMark.position.set(0, result.floor.height_m, 0);
  controls.update();
}

// Drawn joints inside the 3D view and in all ({inside, total}; inside == total: everyone is
// on screen).
function visibleJoints() {
  camera.updateMatrixWorld();
  const frustum = new THREE.Frustum().setFromProjectionMatrix(
    new THREE.Matrix4().multiplyMatrices(camera.projectionMatrix, camera.matrixWorldInverse));
  let inside = 0, total = 0;
  const p = new THREE.Vector3(), m = new THREE.Matrix4();
  people.traverse((o) => {
    if (!o.isInstancedMesh) return;
    for (let i = 0; i < o.count; i++) {
      o.getMatrixAt(i, m); p.setFromMatrixPosition(m); total++;
      if (frustum.containsPoint(p)) inside++;
    }
  });
  return { inside, total };
}

// ---- 2D overlay ----------------------------------------------------------------------------
const view2d = $("view2d");
const g2 = view2d.getContext("2d");

// The video: the session's last processed frame, fetched again when the previous fetch is
// done (at most every 200 ms). Under it the 2D view draws that frame's own result (kept from
// the stream), so picture and skeletons agree; the 3D view stays on the latest result.
const noVideo = () => ({ image: null, frame: null, width: 0, height: 0 });
let video = noVideo();
let videoDrawn = null; // the frame (seq) of the picture under the 2D view now
let drawn2d = null; // the frame of the result drawn in the 2D view now
let videoRun = 0;
const recent = new Map(); // frame → result, the stream's last 60
let latest = null;

async function pollVideo(id, token, run) {
  while (run === videoRun) {
    const started = performance.now();
    if ($("video").checked) {
      const headers = { "X-Session-Token": token };
      if (apiKey) headers.Authorization = `Bearer ${apiKey}`;
      try {
        const path = `v1/sessions/${encodeURIComponent(id)}/frame.jpg?width=${view2d.width}`;
        const r = await fetch(api(path), { headers, cache: "no-store" });
        if (r.ok && run === videoRun) {
          const image = await createImageBitmap(await r.blob());
          video.image?.close(); // the previous picture's memory, now
          video = { image, frame: Number(r.headers.get("x-xnect-frame")),
                    width: image.width, height: image.height };
          if (latest) draw2d();
        }
      } catch (_) { /* the next try */ }
    } else {
      video = noVideo();
    }
    await new Promise((done) => setTimeout(done, Math.max(0, 200 - (performance.now() - started))));
  }
}

function draw2d() {
  const withVideo = video.image !== null && $("video").checked;
  // the result of the frame under the picture; the latest one until that frame's has come
  drawPeople2d((withVideo && recent.get(video.frame)) || latest, withVideo);
}

function drawPeople2d(result, withVideo) {
  const W = view2d.width, H = view2d.height;
  const s = Math.min(W / result.width, H / result.height);
  const ox = (W - result.width * s) / 2, oy = (H - result.height * s) / 2;
  g2.clearRect(0, 0, W, H);
  videoDrawn = null;
  drawn2d = result.frame;
  if (withVideo) {
    g2.drawImage(video.image, ox, oy, result.width * s, result.height * s);
    videoDrawn = video.frame;
  }
  g2.strokeStyle = "#2b323a";
  g2.strokeRect(ox, oy, result.width * s, result.height * s);
  result.people.forEach((person, index) => {
    const color = "#" + colorOf(person.id, index).toString(16).padStart(6, "0");
    const pts = person.joints_2d.map(([u, v]) => [ox + u * s, oy + v * s]);
    g2.strokeStyle = color; g2.fillStyle = color; g2.lineWidth = 2;
    skeleton.parents.forEach((p, j) => {
      if (p < 0 || (person.confidence[j] ?? 1) < 0.1 || (person.confidence[p] ?? 1) < 0.1) return;
      g2.beginPath(); g2.moveTo(...pts[p]); g2.lineTo(...pts[j]); g2.stroke();
    });
    pts.forEach(([x, y], j) => {
      if ((person.confidence[j] ?? 1) < 0.1) return;
      g2.beginPath(); g2.arc(x, y, 2.5, 0, 2 * Math.PI); g2.fill();
    });
    if (person.id !== null && person.id !== undefined && pts[0]) {
      g2.font = "bold 13px sans-serif";
      g2.fillText(String(person.id), pts[0][0] + 6, pts[0][1] - 20);
    }
  });
}

// ---- sessions and the stream ---------------------------------------------------------------
let ws = null;
let counts = { results: 0, errors: 0 };
let stamps = [];

function setState(s) { $("state").textContent = s; }

async function listSessions() {
  const ul = $("sessions");
  try {
    const { sessions } = await getJSON("v1/sessions");
    ul.innerHTML = "";
    if (sessions.length === 0) ul.innerHTML = '<li class="muted">no live session</li>';
    for (const s of sessions) {
      const li = document.createElement("li");
      li.dataset.id = s.id;
      li.className = s.id === $("session-id").value ? "active" : "";
      li.innerHTML = `${s.id}<small>${s.camera.width}×${s.camera.height} · ${s.tracker} · ${s.frames_processed} frames</small>`;
      li.addEventListener("click", () => {
        $("session-id").value = s.id;
        for (const other of ul.children) other.classList.toggle("active", other === li);
        if ($("session-token").value) connect();
        else say("paste the session's token, then connect");
      });
      ul.appendChild(li);
    }
  } catch (e) {
    ul.innerHTML = "";
    say(String(e.message ?? e));
  }
}

function onResult(result) {
  counts.results += 1;
  const now = performance.now();
  stamps.push(now);
  while (stamps.length > 30) stamps.shift();
  $("results-count").textContent = String(counts.results);
  $("frame-number").textContent = String(result.frame);
  $("people-count").textContent = String(result.people.length);
  $("people-ids").textContent = result.people.map((p) => p.id ?? "?").join(", ") || "–";
  if (stamps.length > 1) {
    const fps = ((stamps.length - 1) * 1000) / (stamps[stamps.length - 1] - stamps[0]);
    $("rate").textContent = `${fps.toFixed(1)} /s`;
  }
  lastFloor = result.floor ?? null;
  drawPeople3d(result);
  latest = result;
  recent.set(result.frame, result);
  if (recent.size > 60) recent.delete(recent.keys().next().value);
  draw2d();
  frameView(result);
}

function connect() {
  const id = $("session-id").value.trim();
  const token = $("session-token").value.trim();
  if (!id) { say("choose a session"); return; }
  if (ws) { ws.onclose = null; ws.close(); }
  counts = { results: 0, errors: 0 };
  stamps = [];
  framed = false;
  follow = true;
  const url = api(`v1/sessions/${encodeURIComponent(id)}/stream`);
  url.protocol = location.protocol === "https:" ? "wss:" : "ws:";
  url.searchParams.set("format", "json");
  if (token) url.searchParams.set("token", token);
  if (apiKey) url.searchParams.set("api_key", apiKey);
  setState("connecting");
  ws = new WebSocket(url);
  video = noVideo();
  recent.clear();
  latest = null;
  pollVideo(id, token, ++videoRun);
  ws.onopen = () => { setState("live"); say(`watching ${id}`); };
  ws.onmessage = (ev) => {
    if (typeof ev.data !== "string") return;
    const msg = JSON.parse(ev.data);
    if (msg.type === "error") {
      counts.errors += 1;
      $("errors-count").textContent = String(counts.errors);
      say(`frame ${msg.frame ?? "?"}: ${msg.code}: ${msg.message}`);
      return;
    }
    onResult(msg);
  };
  const mine = ws;
  ws.onclose = async (ev) => {
    setState("closed");
    try {
      await getJSON(`v1/sessions/${encodeURIComponent(id)}`);
    } catch (e) {
      if (String(e.message).includes("HTTP 404")) {
        videoRun += 1; // no more frames to fetch
        setState("ended");
        say(`session ${id} has ended`);
        return;
      }
    }
    say(`stream closed (${ev.code}${ev.reason ? ": " + ev.reason : ""}); retrying in 2 s`);
    setTimeout(() => { if (ws === mine) connect(); }, 2000);
  };
}

function animate() {
  requestAnimationFrame(animate);
  controls.update();
  renderer.render(scene, camera);
}

$("connect").addEventListener("click", connect);
$("refresh").addEventListener("click", listSessions);
$("session-id").value = params.get("session") ?? "";
$("session-token").value = params.get("token") ?? "";
window.xnectViewer = {
  counts: () => ({ ...counts }), scene, camera, controls, people, colorOf, visibleJoints, grid,
  floor: () => lastFloor,
  // the frame (seq) last fetched, its size, and the frame under the 2D view now
  video: () => ({ frame: video.frame, width: video.width, height: video.height, drawn: videoDrawn,
                  result: drawn2d }),
};
animate();
try {
  await loadSkeleton();
} catch (e) {
  say(String(e.message ?? e));
}
await listSessions();
setInterval(listSessions, 3000);
if ($("session-id").value) connect();
