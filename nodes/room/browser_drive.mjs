// Drives the room in headless Chromium for the end-to-end test and the benchmark (playwright-core,
// tools/js/chromium.mjs). Prints one JSON object per line on stdout; reads commands on stdin.
//   node browser_drive.mjs e2e URL SHOTS A.wav B.wav CODE_A CODE_B     (tests/test_room_browser.py)
//   node browser_drive.mjs frames URL SECONDS [SHOT]                   (avatarbooth room --bench)
// frames: one page; frame times over SECONDS once every avatar stands, then {step:"ready"}, a line
// "exported <capture_id> <epoch ms>", and when that avatar was listed and stood.
// e2e: two pages, each its own browser with a fake microphone playing its WAV, WebXR emulated by
// iwer (?xr=emulate). Steps: every avatar loads on both → prints {step:"ready"} and waits for a line
// "exported <capture_id>" → times the new avatar's appearance and loading on both pages → samples A's
// microphone level and B's view of A's visemes → A enters WebXR, the emulated headset turns and
// the controllers move → B's view of A's head direction before/after → A's right controller rolls →
// B's view of A's right hand bone before/after → screenshots.
import { createInterface } from 'node:readline';
import { join } from 'node:path';
import { launchChromium } from '../../tools/js/chromium.mjs';

const [mode, url, ...rest] = process.argv.slice(2);
const out = (o) => process.stdout.write(`${JSON.stringify(o)}\n`);
const lines = createInterface({ input: process.stdin });
const nextLine = () => new Promise((resolve) => lines.once('line', resolve));
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
const state = (page) => page.evaluate(() => window.avatarRoom && window.avatarRoom.state());

async function open(pageUrl, wav, viewport) {
  const extraArgs = ['--use-fake-ui-for-media-stream', '--use-fake-device-for-media-stream',
    '--autoplay-policy=no-user-gesture-required'];
  if (wav) extraArgs.push(`--use-file-for-fake-audio-capture=${wav}`);
  const b = await launchChromium({ viewport, extraArgs, profilePrefix: 'avb-room-' });
  b.page.on('pageerror', (e) => out({ step: 'pageerror', message: e.message }));
  await b.page.goto(pageUrl);
  await b.page.waitForFunction(() => window.avatarRoom && window.avatarRoom.state().connected, null, { timeout: 60000 });
  return b;
}

async function untilLoaded(pages, timeoutMs, ids = null) {
  const t0 = Date.now();
  for (;;) {
    const states = await Promise.all(pages.map(state));
    const done = states.every((s) => s.avatars.length > 0 && s.avatars.every((a) => a.loaded) &&
      (!ids || ids.every((id) => s.avatars.some((a) => a.capture_id === id && a.loaded))));
    if (done) return { ms: Date.now() - t0, states };
    if (Date.now() - t0 > timeoutMs) return { ms: null, states };
    await sleep(250);
  }
}

const mouth = (v) => Math.max(0, ...Object.entries(v || {}).filter(([k]) => k !== 'viseme_sil').map(([, x]) => x));

async function e2e() {
  const [shots, wavA, wavB, codeA, codeB] = rest;
  const vp = { width: 560, height: 350 };
  const A = await open(`${url}${url.includes('?') ? '&' : '?'}quality=low&fps=0.3&xr=emulate&claim=${codeA}`, wavA, vp);
  const B = await open(`${url}${url.includes('?') ? '&' : '?'}quality=low&fps=0.3&xr=emulate&claim=${codeB}`, wavB, vp);
  const loaded = await untilLoaded([A.page, B.page], 120000);
  const [sa, sb] = loaded.states;
  out({ step: 'loaded', ms: loaded.ms, a: sa.avatars.map((x) => [x.capture_id, x.loaded]), b: sb.avatars.map((x) => [x.capture_id, x.loaded]),
    me_a: sa.me, me_b: sb.me, ipd_a: sa.ipd_m, ipd_b: sb.ipd_m });
  await Promise.all([A.page, B.page].map((p) => p.evaluate(() => window.avatarRoom.startMic())));
  out({ step: 'ready' });
  const [, newId, exportedMs] = (await nextLine()).split(' ');
  const tExport = Number(exportedMs);
  for (;;) {   // the pages stamp when they learnt of it and when it stood (their clocks = this machine's)
    const ss = await Promise.all([A.page, B.page].map(state));
    if (ss.every((s) => s.avatars.some((a) => a.capture_id === newId && a.standing_at_ms))) break;
    if (Date.now() - tExport > 90000) break;
    await sleep(200);
  }
  const seen = await Promise.all([A.page, B.page].map(async (p) => (await state(p)).avatars.find((x) => x.capture_id === newId)));
  out({ step: 'new_avatar', capture_id: newId, listed_ms: seen.map((a) => (a ? a.listed_at_ms - tExport : null)),
    loaded_ms: seen.map((a) => (a && a.loaded ? a.loaded_at_ms - tExport : null)),
    standing_ms: seen.map((a) => (a && a.standing_at_ms ? a.standing_at_ms - tExport : null)),
    timings: seen.map((a) => a && a.timings) });
  // visemes: A's microphone level (A's page) against A's mouth as B sees it
  const cidA = (await state(A.page)).me.capture_id;
  const shown = [];   // B's avatar of A: the mouth it shows, sampled now and then
  const t0 = Date.now();
  while (Date.now() - t0 < 20000) {
    const onB = (await state(B.page)).avatars.find((x) => x.capture_id === cidA);
    shown.push(onB ? mouth(onB.visemes) : null);
    await sleep(400);
  }
  const own = (await A.page.evaluate(() => window.avatarRoom.timeline().own)).filter((x) => x[0] >= t0 - 2000);
  const seenB = (await B.page.evaluate((c) => window.avatarRoom.timeline().seen[c] || [], cidA)).filter((x) => x[0] >= t0);
  out({ step: 'visemes', own, seen: seenB, shown, mic_a: (await state(A.page)).mic, mic_b: (await state(B.page)).mic });
  // B turns to A for the pictures, drawn at full resolution from now on
  await B.page.evaluate((c) => { window.avatarRoom.lookAt(c); window.avatarRoom.renderer.setPixelRatio(1); }, cidA);
  await B.page.evaluate(() => window.avatarRoom.fullRate(4000));
  await sleep(3000);
  await B.page.screenshot({ path: join(shots, 'room_b_speaking.png') });
  // WebXR: A enters immersive-vr on the emulated Quest 3; its headset turns 45° left and its hands rise
  const headOnB = async () => (await state(B.page)).avatars.find((x) => x.capture_id === cidA).head;
  const xr = await A.page.evaluate(async () => {
    const r = window.avatarRoom;
    await r.enterXR();
    const d = r.xrDevice;
    d.position.set(0, 1.6, 0);
    d.quaternion.set(0, 0, 0, 1);
    d.controllers.left.position.set(-0.25, 1.2, -0.35);
    d.controllers.right.position.set(0.25, 1.2, -0.35);
    return r.state().xr;
  });
  await sleep(3000);
  const before = await headOnB();
  await A.page.evaluate(() => {
    const d = window.avatarRoom.xrDevice, a = Math.PI / 4;
    d.quaternion.set(0, Math.sin(a / 2), 0, Math.cos(a / 2));    // yaw 45° to the left
    d.controllers.left.position.set(-0.35, 1.55, -0.45);          // both hands raised in front
    d.controllers.right.position.set(0.35, 1.55, -0.45);
  });
  // B redraws (and so re-poses A's avatar) a few times a minute at ?fps=0.3: wait up to 20 s
  let after = await headOnB();
  const tTurn = Date.now();
  while (Date.now() - tTurn < 20000) {
    await sleep(500);
    after = await headOnB();
    const dot = before[0] * after[0] + before[1] * after[1] + before[2] * after[2];
    if (dot < Math.cos(Math.PI / 9)) break;   // turned by more than 20°
  }
  const turnMs = Date.now() - tTurn;
  out({ step: 'xr', presenting: xr, before, after, turn_seen_after_ms: turnMs, xr_a: (await state(A.page)).xr });
  await B.page.evaluate(() => window.avatarRoom.fullRate(4000));
  await sleep(3000);
  await B.page.screenshot({ path: join(shots, 'room_b_sees_a_turn.png') });
  // the wrist: A's right controller rolls 70° about its length (thumb toward the centre); B's view
  // of A's right hand bone must turn with it while the controller stays where it was
  const handOnB = async () => (await state(B.page)).avatars.find((x) => x.capture_id === cidA).hands.right;
  const handBefore = await handOnB();
  await A.page.evaluate(() => {
    const a = (70 * Math.PI) / 180;
    window.avatarRoom.xrDevice.controllers.right.quaternion.set(0, 0, Math.sin(a / 2), Math.cos(a / 2));
  });
  const relDeg = (p, q) => (2 * Math.acos(Math.min(1, Math.abs(p[0] * q[0] + p[1] * q[1] + p[2] * q[2] + p[3] * q[3])))) * 180 / Math.PI;
  let handAfter = handBefore;
  const tWrist = Date.now();
  while (Date.now() - tWrist < 20000) {
    await sleep(500);
    handAfter = await handOnB();
    if (relDeg(handBefore, handAfter) > 45) break;
  }
  out({ step: 'wrist', before: handBefore, after: handAfter, turned_deg: relDeg(handBefore, handAfter), seen_after_ms: Date.now() - tWrist });
  await B.page.evaluate(() => window.avatarRoom.fullRate(5000));
  await sleep(3500);
  await B.page.screenshot({ path: join(shots, 'room_b_sees_a_wrist.png') });
  // the emulated headset shows only the frames drawn (an XR frame not drawn is blank there)
  await A.page.evaluate(() => window.avatarRoom.fullRate(8000));
  await sleep(3500);
  await A.page.screenshot({ path: join(shots, 'room_a_in_xr.png') });
  out({ step: 'fps', a: (await state(A.page)).fps, b: (await state(B.page)).fps,
    latencies: await B.page.evaluate(() => window.avatarRoom.latencies().slice(-300)) });
  await A.close();
  await B.close();
}

async function frames() {
  const [seconds, shot] = rest;
  const vp = { width: 800, height: 500 };
  const P = await open(`${url}${url.includes('?') ? '&' : '?'}quality=low`, null, vp);
  const loaded = await untilLoaded([P.page], 240000);
  await P.page.evaluate(() => window.avatarRoom.frameTimes().length);
  const start = await P.page.evaluate(() => window.avatarRoom.frameTimes().length);
  await sleep(Number(seconds) * 1000);
  const times = await P.page.evaluate((n) => window.avatarRoom.frameTimes(), start);
  if (shot) {   // the lobby folded, so the picture shows the room
    await P.page.evaluate(() => { document.getElementById('fold').click(); window.avatarRoom.fullRate(4000); });
    await sleep(3500);
    await P.page.screenshot({ path: shot });
  }
  const s = await state(P.page);
  out({ step: 'frames', load_ms: loaded.ms, avatars: s.avatars.length, loaded: s.avatars.filter((a) => a.loaded).length,
    frame_ms: times.slice(-Math.max(1, times.length - start)), fps: s.fps, split: s.split });
  out({ step: 'ready' });
  const [, newId, exportedMs] = (await nextLine()).split(' ');
  const t0 = Number(exportedMs);
  let a = null;
  while (Date.now() - t0 < 120000) {
    a = (await state(P.page)).avatars.find((x) => x.capture_id === newId);
    if (a && a.standing_at_ms) break;
    await sleep(200);
  }
  out({ step: 'new_avatar', listed_ms: a ? a.listed_at_ms - t0 : null, loaded_ms: a && a.loaded ? a.loaded_at_ms - t0 : null,
    standing_ms: a && a.standing_at_ms ? a.standing_at_ms - t0 : null, timings: a && a.timings,
    first: s.avatars.map((x) => x.timings) });
  await P.close();
}

try {
  await (mode === 'e2e' ? e2e() : frames());
  process.exit(0);
} catch (e) {
  out({ step: 'error', message: String(e.stack || e) });
  process.exit(1);
}
