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

// seconds to the next blink: people blink every 2–10 s, ~4 s on average (an exponential tail)
function nextBlinkS() { return 1.8 + -Math.log(1 - Math.random()) * 2.4; }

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
    this.loadedAt = null;
    this.listedAt = Date.now();   // when this page learnt of it (the push)
  }

  async load(loader, idleAnimation) {
    const gltf = await loader.loadAsync(this.entry.url);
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
    const angle = 2 * Math.acos(Math.min(1, Math.abs(local.w)));
    if (angle > HEAD_LIMIT_RAD) local.slerp(new THREE.Quaternion(), 1 - HEAD_LIMIT_RAD / angle);
    head.quaternion.copy(local);
  }

  /** Two-bone IK: upper and lower arm so the wrist reaches the hand position (avatar frame),
   *  the elbow bent toward a pole down, out and back (law of cosines in the plane of the pole). */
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
  }
}
