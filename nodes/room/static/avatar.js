// One avatar of the room: its VRM, the idle clip (VRM Animation), random blinks, saccades and
// look-at, visemes, and — when a participant drives it — head and arm poses (two-bone IK on the
// VRM humanoid's normalized bones). Pure three.js / three-vrm; no DOM.
import * as THREE from 'three';
import { createVRMAnimationClip, VRMLookAtQuaternionProxy } from '@pixiv/three-vrm-animation';

const HEAD_LIMIT_RAD = THREE.MathUtils.degToRad(75);
const POSE_STALE_MS = 1500;
const _q = new THREE.Quaternion(), _q2 = new THREE.Quaternion(), _q3 = new THREE.Quaternion();
const _v = new THREE.Vector3(), _v2 = new THREE.Vector3(), _v3 = new THREE.Vector3(), _v4 = new THREE.Vector3();
const FLIP_Y = new THREE.Quaternion().setFromAxisAngle(new THREE.Vector3(0, 1, 0), Math.PI);
const WRIST_LIMIT_RAD = THREE.MathUtils.degToRad(85);
const FOREARM_TWIST_RAD = THREE.MathUtils.degToRad(150);
// the hand bone's rotation (avatar frame) when its controller points straight ahead: from the
// normalized rig's rest (T-pose: the left hand along +X, the right along −X, palms down) to
// pointing forward (+Z) with the palm facing in, thumb up — how a controller is held
const axisQ = (x, y, z, deg) => new THREE.Quaternion().setFromAxisAngle(new THREE.Vector3(x, y, z), THREE.MathUtils.degToRad(deg));
const HAND_AHEAD = { left: axisQ(0, 0, 1, -90).multiply(axisQ(0, 1, 0, -90)),
  right: axisQ(0, 0, 1, 90).multiply(axisQ(0, 1, 0, 90)) };
const IDENTITY = new THREE.Quaternion();

/** The twist of rotation ``q`` about unit ``axis`` (swing–twist decomposition): a new quaternion. */
function twistAbout(q, axis) {
  const d = q.x * axis.x + q.y * axis.y + q.z * axis.z;
  const t = new THREE.Quaternion(axis.x * d, axis.y * d, axis.z * d, q.w);
  return t.lengthSq() < 1e-12 ? t.identity() : t.normalize();
}

/** Rotate ``q`` back toward the identity so it turns at most ``limit`` radians. */
function limitAngle(q, limit) {
  const angle = 2 * Math.acos(Math.min(1, Math.abs(q.w)));
  if (angle > limit) q.slerp(IDENTITY, 1 - limit / angle);
  return q;
}

// seconds to the next blink: people blink every 2–10 s, ~4 s on average (an exponential tail)
function nextBlinkS() { return 1.8 + -Math.log(1 - Math.random()) * 2.4; }

/** A GLTFLoader plugin that times a load: each embedded texture's decode (ms) and the moment the
 *  glTF itself is parsed, before the VRM plugin's afterRoot (register it before VRMLoaderPlugin). */
export class LoadTimingPlugin {
  constructor(parser) { this.parser = parser; this.name = 'avatarbooth_load_timing'; this.textureMs = []; }

  loadTexture(index) {
    const p = this.parser, source = p.json.textures[index].source;
    if (p.json.images[source].uri) return null;          // only the embedded images of a .vrm
    const t = performance.now();
    return p.loadTextureImage(index, source, p.textureLoader).then((tex) => {
      this.textureMs.push(Math.round(performance.now() - t));
      return tex;
    });
  }

  afterRoot(gltf) {
    gltf.userData.parsedAt = performance.now();
    gltf.userData.textureMs = this.textureMs;
    return null;
  }
}

/** Resolves once the GPU has done the commands issued so far (a fence, polled every 8 ms): the
 *  texture uploads and mipmaps happen while the page's thread stays free. */
export function gpuDone(gl) {
  if (!gl.fenceSync) return Promise.resolve();
  const fence = gl.fenceSync(gl.SYNC_GPU_COMMANDS_COMPLETE, 0);
  gl.flush();
  return new Promise((resolve) => {
    const poll = () => {
      if (gl.getSyncParameter(fence, gl.SYNC_STATUS) === gl.SIGNALED) { gl.deleteSync(fence); resolve(); } else setTimeout(poll, 8);
    };
    poll();
  });
}

let prepTarget = null;
/** Everything a first draw of ``root`` sets up — vertex buffers, the bone and morph-target
 *  textures, the programs' uniforms — without the drawing: ``root`` alone (with the scene's lights)
 *  "drawn" into a 1×1 target with every draw range empty. Its first frame in the room then costs
 *  what any frame costs, and the GPU does the uploads while the page's thread stays free. */
function prepareDraw(renderer, scene, camera, root) {
  if (!prepTarget) {
    // drawn like the canvas (sRGB output, the renderer's tone mapping), so the programs set up here
    // are the ones the room's frames use: three.js treats an XR target's colour space so
    prepTarget = new THREE.WebGLRenderTarget(1, 1, { colorSpace: THREE.SRGBColorSpace });
    prepTarget.isXRRenderTarget = true;
  }
  const hidden = scene.children.filter((o) => o !== root && !o.isLight && o.visible);
  const ranges = [];
  root.traverse((o) => { if (o.geometry) { ranges.push([o.geometry, o.geometry.drawRange.count]); o.geometry.drawRange.count = 0; } });
  hidden.forEach((o) => { o.visible = false; });
  const before = renderer.getRenderTarget();
  try {
    renderer.setRenderTarget(prepTarget);
    renderer.render(scene, camera);
  } finally {
    renderer.setRenderTarget(before);
    hidden.forEach((o) => { o.visible = true; });
    ranges.forEach(([g, n]) => { g.drawRange.count = n; });
  }
}

export class RoomAvatar {
  constructor(entry, visemeNames) {
    this.entry = entry;
    this.visemeNames = visemeNames;
    this.root = new THREE.Group();
    this.root.name = `avatar ${entry.capture_id}`;
    this.loaded = false;
    this.vrm = null;
    this.visemes = Object.fromEntries(visemeNames.map((n) => [n, 0]));
    this.targetVisemes = { ...this.visemes };
    this.remote = null;          // the last frame that drives it {flags, head, left, right, t}
    this.lookTarget = new THREE.Object3D();
    this.saccade = new THREE.Vector3();
    this.nextSaccade = 0;
    this.blinkIn = nextBlinkS();
    this.blinkT = -1;
    this.energyAt = -1e9;        // performance.now() of the last clearly open mouth
    this.loadedAt = null;         // Date.now() when parsed and set up
    this.standingAt = null;       // Date.now() after the first frame drawn with it
    this.timings = {};
    this.listedAt = Date.now();   // when this page learnt of it (the push)
    this.listedPerf = performance.now();
  }

  /** Fetch, parse (glTF, then the VRM plugin), set up, compile its shaders (compileAsync: shared by
   *  avatars of the same make, so only the first pays) and upload its textures, waiting for the GPU
   *  without holding the page's thread; `this.timings` gets each stage's end in ms after the start
   *  (performance.now()), the room adds its first frame's. */
  async load(loader, idleAnimation, { renderer = null, camera = null, scene = null, prepare = true } = {}) {
    const t0 = performance.now(), mark = (k) => { this.timings[k] = Math.round(performance.now() - t0); };
    this.timings = { started_ms: Date.now() };
    const res = await fetch(this.entry.url);
    if (!res.ok) throw new Error(`${this.entry.url}: HTTP ${res.status}`);
    const buf = await res.arrayBuffer();
    mark('fetched');
    this.timings.bytes = buf.byteLength;
    const gltf = await loader.parseAsync(buf, '');
    if (gltf.userData.parsedAt) this.timings.gltf = Math.round(gltf.userData.parsedAt - t0);
    this.timings.textures = gltf.userData.textureMs || null;
    mark('vrm');
    const vrm = gltf.userData.vrm;
    if (!vrm) throw new Error(`${this.entry.url} is not a VRM`);
    vrm.scene.traverse((o) => { o.frustumCulled = false; });
    this.vrm = vrm;
    this.root.add(vrm.scene);
    if (vrm.lookAt) {
      const proxy = new VRMLookAtQuaternionProxy(vrm.lookAt);
      proxy.name = 'VRMLookAtQuaternionProxy';
      vrm.scene.add(proxy);
      vrm.lookAt.target = this.lookTarget;
      vrm.lookAt.autoUpdate = true;
    }
    this.mixer = new THREE.AnimationMixer(vrm.scene);
    if (idleAnimation) {
      const action = this.mixer.clipAction(createVRMAnimationClip(idleAnimation, vrm));
      action.time = Math.random() * idleAnimation.duration;   // not all in step
      action.play();
    }
    const h = vrm.humanoid;
    this.bones = {};
    for (const name of ['neck', 'head', 'leftUpperArm', 'leftLowerArm', 'leftHand', 'rightUpperArm', 'rightLowerArm', 'rightHand']) {
      this.bones[name] = h.getNormalizedBoneNode(name);
    }
    // the normalized rig's rest offsets are world-aligned: bone lengths and rest directions
    this.arm = {};
    for (const side of ['left', 'right']) {
      const lower = this.bones[`${side}LowerArm`], hand = this.bones[`${side}Hand`];
      if (!lower || !hand) continue;
      this.arm[side] = { a: lower.position.length(), b: hand.position.length(),
        dirA: lower.position.clone().normalize(), dirB: hand.position.clone().normalize() };
    }
    mark('setup');
    if (renderer && camera) {
      // the programs (shared by avatars of the same make) and the textures, before the first frame
      await renderer.compileAsync(vrm.scene, camera, scene);
      mark('compiled');
      vrm.scene.traverse((o) => {
        for (const m of [].concat(o.material || [])) for (const v of Object.values(m)) if (v && v.isTexture) renderer.initTexture(v);
      });
      if (prepare && scene && !renderer.xr.isPresenting) prepareDraw(renderer, scene, camera, this.root);
      // (not waiting for the GPU to take the uploads: the first frame with it queues behind them,
      // and the room counts it standing when the GPU has drawn that frame)
      mark('prepared');
    }
    this.loaded = true;
    this.loadedAt = Date.now();
    return this;
  }

  /** Eye height over the floor in metres (head bone + a little), for the first-person camera. */
  eyeHeight() {
    const head = this.bones?.head;
    if (!head) return (this.entry.height_m || 1.7) - 0.1;
    this.root.updateMatrixWorld(true);
    return head.getWorldPosition(_v).y - this.root.position.y + 0.08;
  }

  /** Hide the own head for a first-person view: the VRM firstPerson annotations when the file has
   *  them (head meshes thirdPersonOnly); and, as the eyes and lids may sit in a mesh shared with the
   *  body, the raw head bone collapsed for this one avatar. Returns 'annotations' or 'head-bone'. */
  setFirstPerson(camera) {
    const fp = this.vrm?.firstPerson;
    const head = this.vrm?.humanoid.getRawBoneNode('head');
    if (head) head.scale.setScalar(0.001);
    if (fp && fp.meshAnnotations && fp.meshAnnotations.length) {
      fp.setup();
      camera.layers.enable(fp.firstPersonOnlyLayer);
      camera.layers.disable(fp.thirdPersonOnlyLayer);
      return 'annotations';
    }
    return 'head-bone';
  }

  headWorldPosition(out) {
    if (this.bones?.head) return this.bones.head.getWorldPosition(out);
    return out.set(0, (this.entry.height_m || 1.7) - 0.1, 0).applyMatrix4(this.root.matrixWorld);
  }

  /** World forward (+Z of the VRM head) as [x, y, z]. */
  headDirection() {
    if (!this.bones?.head) return [0, 0, 0];
    this.bones.head.getWorldQuaternion(_q);
    const d = _v.set(0, 0, 1).applyQuaternion(_q);
    return [d.x, d.y, d.z];
  }

  /** Mouth openness 0..1: the strongest viseme other than silence. */
  energy() {
    let e = 0;
    for (const n of this.visemeNames) if (n !== 'viseme_sil') e = Math.max(e, this.visemes[n]);
    return e;
  }

  setVisemes(weights) {
    for (const n of this.visemeNames) this.targetVisemes[n] = weights[n] || 0;
  }

  update(dt, now, gaze) {
    if (!this.loaded) return;
    this.mixer.update(dt);
    const em = this.vrm.expressionManager;
    // blinks: closing 70 ms, opening 110 ms; one in seven is a double blink (a second after 0.25 s)
    this.blinkIn -= dt;
    if (this.blinkIn <= 0 && this.blinkT < 0) { this.blinkT = 0; this.blinkIn = nextBlinkS(); this.double = Math.random() < 0.15; }
    let blink = 0;
    if (this.blinkT >= 0) {
      this.blinkT += dt;
      blink = this.blinkT < 0.07 ? this.blinkT / 0.07 : Math.max(0, 1 - (this.blinkT - 0.07) / 0.11);
      if (this.blinkT > 0.18) {
        this.blinkT = -1;
        if (this.double) { this.blinkIn = 0.25; this.double = false; }
      }
    }
    if (em) em.setValue('blink', blink);
    // visemes: follow the driven weights (frames come at ~30 Hz; 25/s keeps the mouth crisp)
    const k = Math.min(1, dt * 25);
    for (const n of this.visemeNames) {
      this.visemes[n] += (this.targetVisemes[n] - this.visemes[n]) * k;
      if (em && em.getExpression(n)) em.setValue(n, this.visemes[n]);
    }
    if (this.energy() > 0.12) this.energyAt = now;
    // gaze: the target the room chose plus small saccades every 0.4–2.5 s
    if (now > this.nextSaccade) {
      this.saccade.set((Math.random() - 0.5) * 0.12, (Math.random() - 0.5) * 0.08, (Math.random() - 0.5) * 0.12);
      this.nextSaccade = now + 400 + Math.random() * 2100;
    }
    this.lookTarget.position.copy(gaze).add(this.saccade);
    this.lookTarget.updateMatrixWorld();
    const r = this.remote;
    if (r && now - r.t < POSE_STALE_MS) {
      this.root.updateMatrixWorld(true);
      if (r.flags & 1) this.poseHead(r.head);
      if (r.flags & 2) this.poseArm('left', r.left);
      if (r.flags & 4) this.poseArm('right', r.right);
    }
    this.vrm.update(dt);
  }

  /** Turn the head to the participant's head rotation (avatar frame, camera convention: looks
   *  along −Z), limited to 75° from the neck. */
  poseHead(pose) {
    const head = this.bones.head, neck = head.parent;
    this.root.getWorldQuaternion(_q);
    const want = _q2.set(pose[3], pose[4], pose[5], pose[6]).multiply(FLIP_Y);   // face +Z
    want.premultiply(_q);                                                         // → world
    neck.updateWorldMatrix(true, false);
    neck.getWorldQuaternion(_q3);
    const local = _q3.invert().multiply(want);
    head.quaternion.copy(limitAngle(local, HEAD_LIMIT_RAD));
  }

  /** Two-bone IK: upper and lower arm so the wrist reaches the hand position (avatar frame),
   *  the elbow bent toward a pole down, out and back (law of cosines in the plane of the pole);
   *  then the hand turns as the controller (or tracked hand) is turned, relative to holding it
   *  straight ahead (HAND_AHEAD): its roll about the forearm turns the forearm (at most 150°), the
   *  rest bends the wrist (at most 85°). */
  poseArm(side, pose) {
    const arm = this.arm[side];
    if (!arm) return;
    const upper = this.bones[`${side}UpperArm`], lower = this.bones[`${side}LowerArm`];
    this.root.getWorldQuaternion(_q);
    const target = _v.set(pose[0], pose[1], pose[2]).applyMatrix4(this.root.matrixWorld);
    upper.updateWorldMatrix(true, false);
    const s = upper.getWorldPosition(_v2);
    const toT = _v3.subVectors(target, s);
    const reach = arm.a + arm.b;
    const d = THREE.MathUtils.clamp(toT.length(), 0.05, reach * 0.999);
    const u = toT.normalize();
    const cosA = THREE.MathUtils.clamp((arm.a * arm.a + d * d - arm.b * arm.b) / (2 * arm.a * d), -1, 1);
    const pole = _v4.set(side === 'left' ? 0.35 : -0.35, -1, -0.45).applyQuaternion(_q);
    pole.addScaledVector(u, -pole.dot(u)).normalize();
    const elbow = new THREE.Vector3().copy(s).addScaledVector(u, arm.a * cosA).addScaledVector(pole, arm.a * Math.sqrt(1 - cosA * cosA));
    const wrist = new THREE.Vector3().copy(s).addScaledVector(u, d);
    // world rotation = (rest direction in world → wanted direction) · root rotation
    const restA = arm.dirA.clone().applyQuaternion(_q), restB = arm.dirB.clone().applyQuaternion(_q);
    const wA = new THREE.Quaternion().setFromUnitVectors(restA, elbow.clone().sub(s).normalize()).multiply(_q);
    const wB = new THREE.Quaternion().setFromUnitVectors(restB, wrist.sub(elbow).normalize()).multiply(_q);
    upper.parent.getWorldQuaternion(_q3);
    upper.quaternion.copy(_q3.invert().multiply(wA));
    lower.quaternion.copy(wA.clone().invert().multiply(wB));
    const hand = this.bones[`${side}Hand`];
    // controller (camera convention: points along −Z) → its turn from straight ahead → the hand;
    // relative to the forearm, split into the twist about the forearm's axis (the forearm turns:
    // pronation/supination) and the swing left for the wrist
    const wHand = _q2.set(pose[3], pose[4], pose[5], pose[6]).multiply(FLIP_Y).multiply(HAND_AHEAD[side]).premultiply(_q);
    const local = wB.invert().multiply(wHand);
    const twist = twistAbout(local, arm.dirB);
    limitAngle(twist, FOREARM_TWIST_RAD);
    lower.quaternion.multiply(twist);
    hand.quaternion.copy(limitAngle(twist.invert().multiply(local), WRIST_LIMIT_RAD));
  }

  /** World rotation [x, y, z, w] of the drawn (raw) hand bones, for tests and monitoring. */
  handRotations() {
    const out = {};
    for (const side of ['left', 'right']) {
      const bone = this.vrm?.humanoid.getRawBoneNode(`${side}Hand`);
      out[side] = bone ? bone.getWorldQuaternion(_q).toArray() : null;
    }
    return out;
  }
}
