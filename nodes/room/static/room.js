// The VR room (paper §6.2): every avatar of the folder standing round a lit space, idling,
// blinking, looking at whoever speaks; visitors claim their avatar, their microphone drives its
// visemes (voice.js) and, in WebXR, their headset and controllers its head and arms. Frames go
// through the room server to every other page (the layout is in nodes/room/protocol.py).
// Test hooks: window.avatarRoom.state() / claim() / startMic() / enterXR() / xrDevice.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { VRMLoaderPlugin } from '@pixiv/three-vrm';
import { VRMAnimationLoaderPlugin } from '@pixiv/three-vrm-animation';
import { gpuDone, LoadTimingPlugin, RoomAvatar } from './avatar.js';

const params = new URLSearchParams(location.search);
// (a remote room's token came in the address once; the server answered with a cookie, which the
// page's requests and its WebSocket carry)
const SEND_HZ = 30;
const FRAME_BYTES = 112;
const $ = (id) => document.getElementById(id);

// ---- WebXR emulation for development and tests (iwer, Meta's emulation runtime): ?xr=emulate
let xrDevice = null;
if (params.get('xr') === 'emulate') {
  const iwer = await import('/vendor/iwer/build/iwer.module.js');
  xrDevice = new iwer.XRDevice(iwer.metaQuest3);
  xrDevice.installRuntime({ forceInstall: true });
}

// ---- scene
// ?quality=low: no multisampling, fewer pixels (software WebGL, weak laptops, tests)
const LOW = params.get('quality') === 'low';
const renderer = new THREE.WebGLRenderer({ antialias: !LOW, desynchronized: LOW });
renderer.setPixelRatio(LOW ? 0.6 : Math.min(window.devicePixelRatio || 1, 2));
renderer.outputColorSpace = THREE.SRGBColorSpace;
renderer.xr.enabled = true;
renderer.xr.setReferenceSpaceType('local-floor');
$('view').appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x27324a);
scene.fog = new THREE.Fog(0x27324a, 14, 40);
const dolly = new THREE.Group();       // where the viewer stands; the XR camera rides on it
const camera = new THREE.PerspectiveCamera(60, 1, 0.05, 100);
dolly.add(camera);
scene.add(dolly);
scene.add(new THREE.HemisphereLight(0xdfe8ff, 0x4a4036, 1.6));
const sun = new THREE.DirectionalLight(0xfff1dc, 2.2);
sun.position.set(4, 9, 5);
scene.add(sun);
const rim = new THREE.DirectionalLight(0x9cc2ff, 0.8);
rim.position.set(-6, 4, -6);
scene.add(rim);
const floor = new THREE.Mesh(new THREE.CircleGeometry(16, 96), new THREE.MeshStandardMaterial({ color: 0x59606b, roughness: 0.95 }));
floor.rotation.x = -Math.PI / 2;
scene.add(floor);
const stage = new THREE.Mesh(new THREE.RingGeometry(1.2, 1.32, 96), new THREE.MeshBasicMaterial({ color: 0x8fb3ff }));
stage.rotation.x = -Math.PI / 2;
stage.position.y = 0.003;
scene.add(stage);
for (let i = 0; i < 12; i++) {   // a ring of columns round the space
  const a = (i / 12) * Math.PI * 2;
  const col = new THREE.Mesh(new THREE.CylinderGeometry(0.18, 0.22, 4, 16), new THREE.MeshStandardMaterial({ color: 0x8d96a6, roughness: 0.6 }));
  col.position.set(Math.sin(a) * 9, 2, Math.cos(a) * 9);
  scene.add(col);
}

function resize() {
  const w = window.innerWidth, h = window.innerHeight;
  renderer.setSize(w, h, false);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
}
window.addEventListener('resize', resize);
resize();

// ---- avatars
const loader = new GLTFLoader();
loader.register((p) => new LoadTimingPlugin(p));
loader.register((p) => new VRMLoaderPlugin(p));
loader.register((p) => new VRMAnimationLoaderPlugin(p));
const idle = loader.loadAsync('/static/idle.vrma').then((g) => g.userData.vrmAnimations?.[0] || null)
  .catch((e) => { status(`idle clip: ${e.message || e}`); return null; });
const avatars = new Map();            // capture_id → RoomAvatar
let visemeNames = [];
let me = { id: null, capture_id: null, firstPerson: null };
let participants = [];
let errors = [];

function labelSprite(text) {
  const c = document.createElement('canvas');
  c.width = 512; c.height = 96;
  const g = c.getContext('2d');
  g.fillStyle = 'rgba(16,20,28,0.7)';
  g.fillRect(0, 0, 512, 96);
  g.fillStyle = '#e8ecf2';
  g.font = '600 44px system-ui, sans-serif';
  g.textAlign = 'center';
  g.fillText(text, 256, 64);
  const s = new THREE.Sprite(new THREE.SpriteMaterial({ map: new THREE.CanvasTexture(c), depthWrite: false }));
  s.scale.set(0.8, 0.15, 1);
  return s;
}

// spots evenly round a circle, each avatar facing the centre (~0.85 m apart when many)
function layout() {
  const list = [...avatars.values()];
  const slots = Math.max(4, list.length);
  const radius = Math.max(2.6, (slots * 0.85) / (2 * Math.PI));
  list.forEach((a, i) => {
    const t = (i / slots) * Math.PI * 2;
    a.root.position.set(Math.sin(t) * radius, 0, Math.cos(t) * radius);
    a.root.rotation.y = t + Math.PI;    // VRM faces +Z: turn it to the centre
    a.spot = t;
  });
  if (me.capture_id && avatars.get(me.capture_id)) standAt(avatars.get(me.capture_id));
}

function syncAvatars(list) {
  let added = false;
  for (const e of list) {
    const old = avatars.get(e.capture_id);
    if (old && old.entry.exported_at === e.exported_at) { old.entry = { ...old.entry, ...e }; continue; }
    if (old) { scene.remove(old.root); avatars.delete(e.capture_id); }
    const a = new RoomAvatar(e, visemeNames);
    avatars.set(e.capture_id, a);
    scene.add(a.root);
    added = true;
    idle.then((clip) => a.load(loader, clip, { renderer, camera, scene })).then(() => {
      const label = labelSprite(`${e.subject || e.capture_id} · ${e.code}`);
      label.position.set(0, (e.height_m || 1.75) + 0.28, 0);
      a.root.add(label);
      if (me.capture_id === e.capture_id) standAt(a);
      renderLobby();
    }).catch((err) => { a.failed = true; errors.push(`${e.capture_id}: ${err.message || err}`); status(`cannot load ${e.subject || e.capture_id}: ${err.message || err}`); });
  }
  if (added) layout();
  renderLobby();
}

// ---- the viewer: a spectator above the circle, or standing in their own avatar's place
function spectate() {
  dolly.position.set(0, 0, 0);
  dolly.rotation.set(0, 0, 0);
  camera.position.set(0, 2.9, 7.6);
  look.yaw = 0; look.pitch = -0.24;
}
function standAt(a) {
  dolly.position.copy(a.root.position);
  dolly.rotation.set(0, a.spot, 0);   // the camera looks along −Z: toward the centre
  camera.position.set(0, a.loaded ? a.eyeHeight() : 1.6, 0);
  look.yaw = 0; look.pitch = 0;
  if (a.loaded && !me.firstPerson) me.firstPerson = a.setFirstPerson(camera);
}
const look = { yaw: 0, pitch: 0, drag: null, keys: new Set() };
spectate();
renderer.domElement.addEventListener('pointerdown', (e) => { look.drag = [e.clientX, e.clientY]; });
window.addEventListener('pointerup', () => { look.drag = null; });
window.addEventListener('pointermove', (e) => {
  if (!look.drag) return;
  look.yaw -= (e.clientX - look.drag[0]) * 0.004;
  look.pitch = THREE.MathUtils.clamp(look.pitch - (e.clientY - look.drag[1]) * 0.004, -1.2, 1.2);
  look.drag = [e.clientX, e.clientY];
});
window.addEventListener('keydown', (e) => { if (e.target.tagName !== 'INPUT') look.keys.add(e.key.toLowerCase()); });
window.addEventListener('keyup', (e) => look.keys.delete(e.key.toLowerCase()));
function desktopControls(dt) {
  if (renderer.xr.isPresenting) return;
  camera.rotation.set(look.pitch, look.yaw, 0, 'YXZ');
  if (me.capture_id) return;          // a participant stays on their spot; the head turns
  const k = look.keys, step = 2.0 * dt;
  const fwd = (k.has('w') || k.has('arrowup') ? 1 : 0) - (k.has('s') || k.has('arrowdown') ? 1 : 0);
  const side = (k.has('d') || k.has('arrowright') ? 1 : 0) - (k.has('a') || k.has('arrowleft') ? 1 : 0);
  if (fwd || side) {
    const dir = new THREE.Vector3(side, 0, -fwd).applyAxisAngle(new THREE.Vector3(0, 1, 0), look.yaw);
    camera.position.addScaledVector(dir, step);
  }
}

// ---- network
let ws = null, wsOpen = false;
const latencies = [];
// timelines for tests and monitoring (Date.now() ms): own [t, mic level, mouth]; seen[cid] [received,
// sent, mouth in the frame, mouth the avatar shows]
const timeline = { own: [], seen: {} };
const mouthOf = (v) => Math.max(0, ...Object.entries(v || {}).filter(([k]) => k !== 'viseme_sil').map(([, x]) => x));
function record(list, item) { list.push(item); if (list.length > 3000) list.splice(0, 1000); }
function connect() {
  const proto = location.protocol === 'https:' ? 'wss' : 'ws';
  ws = new WebSocket(`${proto}://${location.host}/ws`);
  ws.binaryType = 'arraybuffer';
  ws.onopen = () => { wsOpen = true; status('connected'); };
  ws.onclose = (e) => {
    wsOpen = false;
    status(`disconnected${e.reason ? `: ${e.reason}` : ''}; reconnecting…`);
    me.capture_id = me.capture_id || null;
    setTimeout(connect, 1500);
  };
  ws.onmessage = (e) => (typeof e.data === 'string' ? onControl(JSON.parse(e.data)) : onFrame(e.data));
}
let wantClaim = params.get('claim') || null;
function onControl(msg) {
  if (msg.type === 'hello') {
    me.id = msg.id;
    visemeNames = msg.visemes || visemeNames;
    participants = msg.participants || [];
    syncAvatars(msg.avatars || []);
    if (me.capture_id) send({ type: 'claim', capture_id: me.capture_id });   // after a reconnect
    else if (wantClaim) claim(wantClaim);
  } else if (msg.type === 'avatars') {
    syncAvatars(msg.avatars);
  } else if (msg.type === 'participants') {
    participants = msg.participants;
    renderLobby();
  } else if (msg.type === 'claimed') {
    me.capture_id = msg.capture_id;
    const a = avatars.get(msg.capture_id);
    if (a) { standAt(a); a.remote = null; }
    // where the page itself draws the two eyes (the emulated headset), it uses the visitor's IPD
    if (xrDevice && typeof a?.entry.ipd_mm === 'number') xrDevice.ipd = a.entry.ipd_mm / 1000;
    $('mic').disabled = false;
    if (!$('lobby').classList.contains('folded')) $('fold').click();   // the room, not the list, from now on
    status(`you are ${a?.entry.subject || msg.capture_id}; set the headset's lenses to ${a?.entry.ipd_mm?.toFixed(1) ?? '?'} mm`);
    renderLobby();
  } else if (msg.type === 'error') {
    status(msg.error);
  }
}
function onFrame(buf) {
  const bytes = new Uint8Array(buf);
  const n = bytes[0];
  const cid = new TextDecoder().decode(bytes.subarray(1, 1 + n));
  const a = avatars.get(cid);
  if (!a || bytes.length !== 1 + n + FRAME_BYTES) return;
  const f = readFrame(new DataView(buf, 1 + n, FRAME_BYTES));
  latencies.push(Date.now() - f.sent_ms);
  if (latencies.length > 2000) latencies.splice(0, 1000);
  a.remote = { ...f, t: performance.now() };
  a.setVisemes(f.visemes);
  record(timeline.seen[cid] || (timeline.seen[cid] = []), [Date.now(), f.sent_ms, mouthOf(f.visemes), a.energy()]);
}
function readFrame(dv) {
  const pose = (at) => Array.from({ length: 7 }, (_, i) => dv.getFloat32(at + 4 * i, true));
  const visemes = {};
  visemeNames.forEach((name, i) => { visemes[name] = dv.getUint8(96 + i) / 255; });
  return { flags: dv.getUint8(1), seq: dv.getUint16(2, true), sent_ms: dv.getFloat64(4, true),
    head: pose(12), left: pose(40), right: pose(68), visemes };
}
function send(msg) { if (wsOpen) ws.send(JSON.stringify(msg)); }
function claim(codeOrId) {
  wantClaim = null;
  const byId = avatars.has(codeOrId);
  send(byId ? { type: 'claim', capture_id: codeOrId } : { type: 'claim', code: String(codeOrId) });
}

// ---- what this participant sends, SEND_HZ times a second
let seq = 0, lastTick = performance.now(), voice = null;
const grips = [0, 1].map((i) => { const g = renderer.xr.getControllerGrip(i); dolly.add(g); return g; });
const hands = { left: null, right: null };
grips.forEach((g) => {
  g.addEventListener('connected', (e) => { hands[e.data.handedness] = g; });
  g.addEventListener('disconnected', (e) => { if (hands[e.data.handedness] === g) hands[e.data.handedness] = null; });
});
function poseIn(root, obj) {   // an object's world pose in the avatar's frame, [x y z qx qy qz qw]
  obj.updateMatrixWorld(true);
  const m = new THREE.Matrix4().copy(root.matrixWorld).invert().multiply(obj.matrixWorld);
  const p = new THREE.Vector3(), q = new THREE.Quaternion(), s = new THREE.Vector3();
  m.decompose(p, q, s);
  return [p.x, p.y, p.z, q.x, q.y, q.z, q.w];
}
function ownFrame(a) {
  const xr = renderer.xr.isPresenting;
  a.root.updateMatrixWorld(true);
  const head = poseIn(a.root, xr ? renderer.xr.getCamera() : camera);
  const left = xr && hands.left ? poseIn(a.root, hands.left) : null;
  const right = xr && hands.right ? poseIn(a.root, hands.right) : null;
  const visemes = voice?.running ? voice.values : null;
  const buf = new ArrayBuffer(FRAME_BYTES), dv = new DataView(buf);
  dv.setUint8(0, 1);
  dv.setUint8(1, 1 | (left ? 2 : 0) | (right ? 4 : 0) | (xr ? 8 : 0));
  dv.setUint16(2, seq++ & 0xffff, true);
  dv.setFloat64(4, Date.now(), true);
  [[12, head], [40, left], [68, right]].forEach(([at, p]) => (p || [0, 0, 0, 0, 0, 0, 1]).forEach((x, i) => dv.setFloat32(at + 4 * i, x, true)));
  visemeNames.forEach((n, i) => dv.setUint8(96 + i, Math.round(Math.min(1, Math.max(0, visemes?.[n] || 0)) * 255)));
  return { buf, frame: { flags: dv.getUint8(1), head, left, right, visemes: visemes ? { ...visemes } : {} } };
}
let ticks = 0;
setInterval(() => {
  ticks += 1;
  const now = performance.now();
  if (voice) voice.update(now - lastTick);
  lastTick = now;
  if (voice?.running) record(timeline.own, [Date.now(), voice.level, mouthOf(voice.values)]);
  const a = me.capture_id && avatars.get(me.capture_id);
  if (!a || !a.loaded || !wsOpen) return;
  const { buf, frame } = ownFrame(a);
  ws.send(buf);
  a.remote = { ...frame, t: now };        // drive the own avatar too (the arms in first person)
  a.setVisemes(frame.visemes);
}, 1000 / SEND_HZ);

async function startMic() {
  if (voice?.running) return voice;
  voice = new (await import('./voice.js')).Voice(visemeNames);
  try {
    await voice.start();
    $('mic').textContent = 'Microphone on';
    $('mic').disabled = true;
  } catch (e) {
    voice.error = String(e.message || e);
    status(`microphone: ${voice.error}`);
  }
  return voice;
}

async function enterXR() {
  if (!navigator.xr || !(await navigator.xr.isSessionSupported('immersive-vr'))) throw new Error('this browser has no WebXR immersive-vr');
  const session = await navigator.xr.requestSession('immersive-vr', { optionalFeatures: ['local-floor'] });
  await renderer.xr.setSession(session);
  camera.position.set(0, 0, 0);          // the headset gives the eye height
  camera.rotation.set(0, 0, 0);
  return true;
}

// ---- lobby
function status(text) { $('status').textContent = text; }
function renderLobby() {
  const rows = [...avatars.values()].map((a) => {
    const e = a.entry;
    const taken = participants.find((p) => p.capture_id === e.capture_id);
    const mine = me.capture_id === e.capture_id;
    const tr = document.createElement('tr');
    tr.className = mine ? 'mine' : taken ? 'taken' : '';
    tr.dataset.captureId = e.capture_id;
    const ipd = typeof e.ipd_mm === 'number' ? `${e.ipd_mm.toFixed(1)} mm` : '–';
    tr.innerHTML = `<td></td><td><code>${e.code}</code></td><td>${ipd}</td><td></td>`;
    tr.cells[0].textContent = e.subject || e.capture_id;
    const b = document.createElement('button');
    b.textContent = mine ? 'you' : taken ? 'taken' : a.loaded ? 'be' : '…';
    b.disabled = mine || !!taken || !a.loaded;
    b.onclick = () => { claim(e.capture_id); startMic(); };
    tr.cells[3].appendChild(b);
    return tr;
  });
  $('avatars').replaceChildren(...rows);
}
$('join').onclick = () => { claim($('code').value); startMic(); };
$('mic').onclick = () => startMic();
$('fold').onclick = () => { $('lobby').classList.toggle('folded'); $('fold').textContent = $('lobby').classList.contains('folded') ? 'Show' : 'Hide'; };
$('vr').onclick = () => enterXR().catch((e) => status(String(e.message || e)));
if (navigator.xr) navigator.xr.isSessionSupported('immersive-vr').then((ok) => { $('vr').disabled = !ok; }).catch(() => {});

// ---- the frame loop
const clock = new THREE.Clock();
const frameTimes = [];
const split = { update: 0, render: 0 };   // ms of the last frame's avatar update and draw call
let frames = 0, fps = 0, fpsT = performance.now(), lastFrameAt = null;
const gaze = new THREE.Vector3(), tmp = new THREE.Vector3();
function speaker(now, exceptId) {   // the avatar whose mouth moved most recently (within 0.8 s)
  let best = null;
  for (const a of avatars.values()) if (a.entry.capture_id !== exceptId && now - a.energyAt < 800 && (!best || a.energyAt > best.energyAt)) best = a;
  return best;
}
// ?quality=low (software WebGL, emulated XR): at most ?fps= frames/s (default 15), and a new frame
// only once the GPU has finished the last one (a fence, polled without blocking): a frame's drawing
// holds the page's thread, and the network and the microphone must keep their pace
const LOW_FRAME_MS = 1000 / Math.max(0.2, Number(params.get('fps')) || 15);
const gl = renderer.getContext();
let fence = null;
const LOAD_HOLD_MS = 2500;
let fullRateUntil = 0;              // performance.now() until which every frame is drawn (screenshots)
let fenceAt = 0, gpuFrameMs = 0;   // when the last frame's fence was set; how long the GPU took
function gpuBusy() {
  if (!fence) return false;
  if (gl.getSyncParameter(fence, gl.SYNC_STATUS) !== gl.SIGNALED) return true;
  gl.deleteSync(fence);
  fence = null;
  gpuFrameMs = performance.now() - fenceAt;
  return false;
}
renderer.setAnimationLoop(() => {
  const t0 = performance.now();
  // an avatar that has just been set up is drawn at once (it is "standing" from that frame on)
  let arrival = false, loading = false, holding = false;
  for (const a of avatars.values()) {
    if (a.loaded && a.standingAt === null) arrival = true;
    if (!a.loaded && !a.failed) {
      loading = true;
      if (t0 - a.listedPerf < LOAD_HOLD_MS) holding = true;
    }
  }
  // software WebGL draws on the same cores that fetch, decode and parse: a new avatar's first
  // LOAD_HOLD_MS get them whole (no frame starts, none is in flight when it arrives); after that,
  // frames leave them two thirds of the time
  const gap = !LOW || !loading ? LOW_FRAME_MS : holding ? Infinity : Math.max(LOW_FRAME_MS, 2 * gpuFrameMs);
  const busy = LOW && gpuBusy();     // polled every tick, so gpuFrameMs is the GPU's own time
  if (LOW && lastFrameAt !== null && !arrival && t0 > fullRateUntil && (t0 - lastFrameAt < gap || busy)) {
    // not drawing this frame: in XR still take the headset's pose (the frames sent carry it)
    if (renderer.xr.isPresenting) renderer.xr.updateCamera(camera);
    return;
  }
  const dt = Math.min(clock.getDelta(), 0.1);
  desktopControls(dt);
  const eye = (renderer.xr.isPresenting ? renderer.xr.getCamera() : camera).getWorldPosition(new THREE.Vector3());
  for (const a of avatars.values()) {
    if (!a.loaded) continue;
    const s = speaker(t0, a.entry.capture_id);
    if (s) s.headWorldPosition(gaze);
    else if (eye.distanceTo(a.root.position) < 6 && me.capture_id !== a.entry.capture_id) gaze.copy(eye);
    else gaze.copy(tmp.set(0, 1.5, 0));
    a.update(dt, t0, gaze);
  }
  const t1 = performance.now();
  renderer.render(scene, camera);
  split.update = t1 - t0; split.render = performance.now() - t1;
  if (arrival) {   // standing once the GPU has drawn that frame
    const arrived = [...avatars.values()].filter((a) => a.loaded && a.standingAt === null);
    arrived.forEach((a) => { a.standingAt = 0; a.timings.first_frame = Math.round(split.render); a.timings.gpu_frame = Math.round(gpuFrameMs); });
    gpuDone(gl).then(() => arrived.forEach((a) => { a.standingAt = Date.now(); }));
  }
  if (LOW && gl.fenceSync) { fence = gl.fenceSync(gl.SYNC_GPU_COMMANDS_COMPLETE, 0); gl.flush(); fenceAt = performance.now(); }
  frames += 1;
  if (lastFrameAt !== null) frameTimes.push(t0 - lastFrameAt);   // frame time: start to start
  lastFrameAt = t0;
  if (frameTimes.length > 600) frameTimes.splice(0, 300);
  if (t0 - fpsT >= 1000) { fps = (frames * 1000) / (t0 - fpsT); frames = 0; fpsT = t0; }
});

// ---- for tests and monitoring (visemes: the weights each avatar is driven with now, from its
// participant's latest frame; the face eases to them on the next frame drawn)
window.avatarRoom = {
  state() {
    return {
      avatars: [...avatars.values()].map((a) => ({ capture_id: a.entry.capture_id, loaded: a.loaded,
        visemes: { ...a.targetVisemes }, head: a.headDirection(), hands: a.handRotations(), loaded_at_ms: a.loadedAt, standing_at_ms: a.standingAt,
        listed_at_ms: a.listedAt, announced_ms: a.entry.announced_ms, timings: { ...a.timings } })),
      fps, split: { ...split },
      me: { ...me }, participants, errors: [...errors],
      mic: voice ? { running: voice.running, level: voice.level, error: voice.error, values: { ...voice.values } } : null,
      xr: renderer.xr.isPresenting, ipd_m: xrDevice ? xrDevice.ipd : null, connected: wsOpen, sent: seq, ticks,
    };
  },
  frameTimes: () => [...frameTimes],
  latencies: () => [...latencies],
  timeline: () => timeline,
  claim, startMic, enterXR, xrDevice, scene, renderer, camera, loader,
  /** Draw every frame for ``ms`` (an emulated headset shows only the frames drawn). */
  fullRate(ms) { fullRateUntil = performance.now() + ms; },
  /** Turn the desktop view toward an avatar's head (an attendant's "look at", and screenshots). */
  lookAt(captureId) {
    const a = avatars.get(captureId);
    if (!a || !a.loaded) return false;
    const d = a.headWorldPosition(new THREE.Vector3());
    dolly.updateMatrixWorld(true);
    dolly.worldToLocal(d).sub(camera.position);
    look.yaw = Math.atan2(-d.x, -d.z);
    look.pitch = Math.atan2(d.y, Math.hypot(d.x, d.z));
    return true;
  },
};
connect();
