// The page of `micelle serve`: draws the frames the server streams over /ws
// (u32 N, N x 3 f32 positions, N f32 speeds, little-endian) as instanced
// spheres coloured by speed, and sends the user's commands back as JSON text.
import {
  AmbientLight, BoxGeometry, Color, DirectionalLight, DynamicDrawUsage, EdgesGeometry,
  IcosahedronGeometry, InstancedBufferAttribute, InstancedMesh, LineBasicMaterial, LineSegments,
  Mesh, MeshLambertMaterial, MeshStandardMaterial, PerspectiveCamera, Plane, Raycaster, Scene,
  SphereGeometry, Vector2, Vector3, WebGLRenderer, OrbitControls,
} from './three.module.min.js';

const G = 9.81;
const MAX_SPEED = 3.0; // m/s at the red end of the colour scale
const el = (id) => document.getElementById(id);

const renderer = new WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
el('view').appendChild(renderer.domElement);
const scene = new Scene();
scene.background = new Color(0x101418);
const camera = new PerspectiveCamera(45, 1, 0.05, 100);
camera.position.set(2.6, 2.4, 3.4);
const controls = new OrbitControls(camera, renderer.domElement);
controls.enableDamping = true;
scene.add(new AmbientLight(0xffffff, 0.55));
const sun = new DirectionalLight(0xffffff, 1.6);
sun.position.set(3, 6, 4);
scene.add(sun);

let particles = null; // InstancedMesh, grown as fluid is dropped in
let radius = 0.025;
let box = null;
const sphere = new Mesh(
  new SphereGeometry(1, 32, 16),
  new MeshStandardMaterial({ color: 0xffd54f, transparent: true, opacity: 0.45, roughness: 0.4 }),
);
sphere.visible = false;
scene.add(sphere);

function resize() {
  const w = window.innerWidth, h = window.innerHeight;
  renderer.setSize(w, h);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
}
window.addEventListener('resize', resize);
resize();

// Blue (at rest) through cyan and white to orange and red (MAX_SPEED and faster).
const STOPS = [[0.17, 0.42, 0.85], [0.37, 0.83, 0.9], [0.95, 0.95, 0.95], [0.96, 0.65, 0.23], [0.85, 0.2, 0.17]];
function speedColour(s, out, k) {
  const t = Math.min(Math.max(s / MAX_SPEED, 0), 1) * (STOPS.length - 1);
  const i = Math.min(Math.floor(t), STOPS.length - 2), f = t - i;
  for (let c = 0; c < 3; c++) out[3 * k + c] = STOPS[i][c] * (1 - f) + STOPS[i + 1][c] * f;
}

function ensureCapacity(n) {
  if (particles && particles.instanceMatrix.count >= n) return;
  let cap = 1024;
  while (cap < n) cap *= 2;
  if (particles) { scene.remove(particles); particles.dispose(); }
  const geo = new IcosahedronGeometry(radius * 1.15, 1);
  particles = new InstancedMesh(geo, new MeshLambertMaterial(), cap);
  particles.instanceMatrix.setUsage(DynamicDrawUsage);
  particles.instanceColor = new InstancedBufferAttribute(new Float32Array(3 * cap), 3);
  particles.instanceColor.setUsage(DynamicDrawUsage);
  particles.frustumCulled = false;
  const m = particles.instanceMatrix.array;
  for (let k = 0; k < cap; k++) { m[16 * k] = m[16 * k + 5] = m[16 * k + 10] = m[16 * k + 15] = 1; }
  scene.add(particles);
}

let framesSeen = [];
function showFrame(buf) {
  const n = new DataView(buf).getUint32(0, true);
  if (buf.byteLength !== 4 + 16 * n) return;
  const pos = new Float32Array(buf, 4, 3 * n);
  const speed = new Float32Array(buf, 4 + 12 * n, n);
  ensureCapacity(n);
  const m = particles.instanceMatrix.array, col = particles.instanceColor.array;
  for (let k = 0; k < n; k++) {
    m[16 * k + 12] = pos[3 * k]; m[16 * k + 13] = pos[3 * k + 1]; m[16 * k + 14] = pos[3 * k + 2];
    speedColour(speed[k], col, k);
  }
  particles.count = n;
  particles.instanceMatrix.needsUpdate = true;
  particles.instanceColor.needsUpdate = true;
  fresh = true;
  received += 1;
  const now = performance.now();
  framesSeen.push(now);
  while (framesSeen.length && now - framesSeen[0] > 1000) framesSeen.shift();
}

function showBox(lo, hi) {
  const size = [0, 1, 2].map((a) => hi[a] - lo[a] + 2 * radius);
  const edges = new LineSegments(
    new EdgesGeometry(new BoxGeometry(...size)),
    new LineBasicMaterial({ color: 0x8fa3b3 }),
  );
  edges.position.set(...[0, 1, 2].map((a) => 0.5 * (lo[a] + hi[a])));
  scene.add(edges);
  const c = new Vector3(...[0, 1, 2].map((a) => 0.5 * (lo[a] + hi[a])));
  controls.target.copy(c);
  const span = Math.max(...size);
  camera.position.copy(c).add(new Vector3(0.9 * span, 0.75 * span, 1.25 * span));
  controls.update();
}

// ---- the socket -------------------------------------------------------------

// The run's token came in the address the server printed (the page's cookie
// holds it too, for a reload without it).
const token = new URLSearchParams(location.search).get('token');
const ws = new WebSocket(`ws://${location.host}/ws${token ? `?token=${encodeURIComponent(token)}` : ''}`);
ws.binaryType = 'arraybuffer';
const send = (msg) => { if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(msg)); };
let paused = false;
let lastStats = null;

function say(text, error = false) {
  const m = el('message');
  m.textContent = text;
  m.className = error ? 'error' : '';
}

ws.onopen = () => say('connected');
ws.onclose = () => say('the server closed the connection', true);
ws.onmessage = (ev) => {
  if (typeof ev.data !== 'string') { showFrame(ev.data); return; }
  const msg = JSON.parse(ev.data);
  if (msg.type === 'scene') {
    radius = msg.particle_radius;
    box = msg.box;
    showBox(box[0], box[1]);
    const sel = el('solver');
    sel.innerHTML = '';
    for (const s of msg.solvers) sel.add(new Option(s, s));
  } else if (msg.type === 'stats') {
    lastStats = msg;
    showStats(msg);
  } else if (msg.type === 'ok') {
    say(msg.message);
  } else if (msg.type === 'error') {
    say(msg.message, true);
  }
};

function showStats(s) {
  paused = s.paused;
  el('pause').textContent = paused ? 'Resume' : 'Pause';
  const sel = el('solver');
  const kind = s.solver.split('+')[0];
  if (document.activeElement !== sel && sel.value !== kind) sel.value = kind;
  const rows = [
    ['solver', s.solver],
    ['frame', `${s.frame} (${s.time_s.toFixed(2)} s)`],
    ['particles', s.particles.toLocaleString()],
    ['solver ms / frame', s.ms_per_frame.toFixed(1)],
    ['frames / s sent, received', `${s.delivered_fps}, ${framesSeen.length}`],
    ['kinetic energy', `${s.kinetic_energy.toFixed(4)} J/kg`],
    ['height', `${s.height_m.toFixed(3)} m`],
    ['out of the box', s.outside],
  ];
  el('stats').innerHTML = rows.map(([k, v]) => `<tr><td>${k}</td><td>${v}</td></tr>`).join('');
  if (s.sphere) {
    sphere.visible = true;
    sphere.position.set(...s.sphere[0]);
    sphere.scale.setScalar(s.sphere[1]);
  } else {
    sphere.visible = false;
  }
  if (s.error) say(s.error, true);
}

// ---- the controls -----------------------------------------------------------

el('pause').onclick = () => send({ type: paused ? 'resume' : 'pause' });
el('step').onclick = () => send({ type: 'step' });
el('reset').onclick = () => {
  el('tiltx').value = 0; el('tiltz').value = 0;
  send({ type: 'reset' });
};
el('emit').onclick = () => send({ type: 'emit' });
el('solver').onchange = (e) => send({ type: 'solver', value: e.target.value });

// Tilting the container is gravity turned the other way.
function tiltGravity() {
  const ax = (el('tiltx').value * Math.PI) / 180, az = (el('tiltz').value * Math.PI) / 180;
  const g = new Vector3(0, -G, 0);
  g.applyAxisAngle(new Vector3(0, 0, 1), ax).applyAxisAngle(new Vector3(1, 0, 0), az);
  return [g.x, g.y, g.z];
}
el('tiltx').oninput = el('tiltz').oninput = () => send({ type: 'gravity', value: tiltGravity() });
el('level').onclick = () => {
  el('tiltx').value = 0; el('tiltz').value = 0;
  send({ type: 'gravity', value: [0, -G, 0] });
};
// A shake: gravity swings side to side for a second and a half, then settles.
el('shake').onclick = () => {
  const t0 = performance.now();
  const timer = setInterval(() => {
    const t = (performance.now() - t0) / 1000;
    if (t > 1.5) { clearInterval(timer); send({ type: 'gravity', value: tiltGravity() }); return; }
    const g = tiltGravity();
    g[0] += 12 * Math.sin(2 * Math.PI * 2.5 * t);
    send({ type: 'gravity', value: g });
  }, 40);
};

// Pushing: with the box ticked, dragging moves a sphere through the pool, on
// the level plane halfway up the fluid (the sphere's radius above the floor at
// least).
const ray = new Raycaster();
const pointer = new Vector2();
let pushing = false, lastPush = 0;
function pushAt(ev) {
  if (!box) return;
  const rect = renderer.domElement.getBoundingClientRect();
  pointer.set(((ev.clientX - rect.left) / rect.width) * 2 - 1, -((ev.clientY - rect.top) / rect.height) * 2 + 1);
  ray.setFromCamera(pointer, camera);
  const r = Number(el('radius').value);
  const depth = lastStats ? 0.5 * lastStats.height_m : 0;
  const plane = new Plane(new Vector3(0, 1, 0), -(box[0][1] + Math.max(depth, r)));
  const hit = ray.ray.intersectPlane(plane, new Vector3());
  if (!hit) return;
  const now = performance.now();
  if (now - lastPush < 30) return;
  lastPush = now;
  send({ type: 'push', position: [hit.x, hit.y, hit.z], radius: r });
}
renderer.domElement.addEventListener('pointerdown', (ev) => {
  if (!el('push').checked) return;
  pushing = true;
  controls.enabled = false;
  pushAt(ev);
});
renderer.domElement.addEventListener('pointermove', (ev) => { if (pushing) pushAt(ev); });
window.addEventListener('pointerup', () => {
  if (!pushing) return;
  pushing = false;
  controls.enabled = true;
  send({ type: 'release' });
});

// After drawing, the page says how many frames it has: the server keeps at most
// two more on the way, so a page that draws slowly gets fewer frames, not late
// ones. A count, not one message per frame: two frames that came between two
// drawings are acknowledged together.
let fresh = false, received = 0;
function animate() {
  requestAnimationFrame(animate);
  controls.update();
  renderer.render(scene, camera);
  if (fresh) { fresh = false; send({ type: 'drawn', frames: received }); }
}
animate();
setInterval(() => { if (lastStats) showStats(lastStats); }, 500);
