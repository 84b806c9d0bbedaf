// Loads each avatar named in ?files=a.glb,b.vrm with three.js (+ VRMLoaderPlugin), finds the humanoid
// bones and expressions, renders it, poses an arm and sets a viseme, and reports how many pixels
// changed. Results go to window.__result (read by browser_check.mjs); window.__done = true at the end.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { VRMLoaderPlugin, VRMMetaLoaderPlugin } from '@pixiv/three-vrm';
import { addViewerLights, CLEAR_COLOUR } from './lighting.mjs';

const W = 480, H = 640;
const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
renderer.setPixelRatio(1);
renderer.setSize(W, H);
renderer.setClearColor(CLEAR_COLOUR, 1);
document.body.appendChild(renderer.domElement);

const REQUIRED = ['hips', 'spine', 'head', 'leftUpperLeg', 'leftLowerLeg', 'leftFoot', 'rightUpperLeg',
  'rightLowerLeg', 'rightFoot', 'leftUpperArm', 'leftLowerArm', 'leftHand', 'rightUpperArm', 'rightLowerArm',
  'rightHand'];
const PRESETS = ['aa', 'ih', 'ou', 'ee', 'oh', 'blink', 'blinkLeft', 'blinkRight', 'lookUp', 'lookDown',
  'lookLeft', 'lookRight'];

function frame(scene, camera) {
  renderer.render(scene, camera);
  const gl = renderer.getContext();
  const px = new Uint8Array(W * H * 4);
  gl.readPixels(0, 0, W, H, gl.RGBA, gl.UNSIGNED_BYTE, px);
  return px;
}
function diff(a, b) {
  let n = 0;
  for (let i = 0; i < a.length; i += 4) {
    if (Math.abs(a[i] - b[i]) + Math.abs(a[i + 1] - b[i + 1]) + Math.abs(a[i + 2] - b[i + 2]) > 24) n++;
  }
  return n;
}
function foreground(a) {
  let n = 0;
  for (let i = 0; i < a.length; i += 4) {
    if (Math.abs(a[i] - 0x20) + Math.abs(a[i + 1] - 0x24) + Math.abs(a[i + 2] - 0x28) > 24) n++;
  }
  return n;
}
function shot() { return renderer.domElement.toDataURL('image/png'); }

async function check(url) {
  const out = { url, ok: false };
  const loader = new GLTFLoader();
  // the thumbnail (meta.thumbnailImage) is loaded only when asked for
  loader.register((parser) => new VRMLoaderPlugin(parser, {
    metaPlugin: new VRMMetaLoaderPlugin(parser, { needThumbnailImage: true }) }));
  const gltf = await loader.loadAsync(url);
  const vrm = gltf.userData.vrm || null;
  out.isVrm = !!vrm;
  const scene = new THREE.Scene();
  addViewerLights(scene);
  const root = vrm ? vrm.scene : gltf.scene;
  scene.add(root);
  root.updateMatrixWorld(true);

  // morph targets and bones as a plain glTF consumer sees them
  const morphNames = new Set();
  const skinned = [];
  root.traverse((o) => {
    if (o.isSkinnedMesh) skinned.push(o);
    if (o.morphTargetDictionary) Object.keys(o.morphTargetDictionary).forEach((k) => morphNames.add(k));
  });
  out.skinnedMeshes = skinned.length;
  out.boneCount = skinned.length ? skinned[0].skeleton.bones.length : 0;
  out.morphTargetNames = morphNames.size;
  out.hasVisemeAa = morphNames.has('viseme_aa');
  const box = new THREE.Box3().setFromObject(root);
  out.bbox = { min: box.min.toArray(), max: box.max.toArray() };

  let armBone, headPos = new THREE.Vector3();
  if (vrm) {
    out.humanBones = REQUIRED.filter((b) => vrm.humanoid.getNormalizedBoneNode(b));
    out.missingBones = REQUIRED.filter((b) => !vrm.humanoid.getNormalizedBoneNode(b));
    out.expressions = vrm.expressionManager.expressions.map((e) => e.expressionName);
    out.missingPresets = PRESETS.filter((p) => !vrm.expressionManager.getExpression(p));
    out.lookAtType = vrm.lookAt ? vrm.lookAt.applier.constructor.name : null;
    out.firstPerson = vrm.firstPerson ? vrm.firstPerson.meshAnnotations.map((a) => a.type) : [];
    out.metaAvatarPermission = vrm.meta ? vrm.meta.avatarPermission : null;
    out.metaName = vrm.meta ? vrm.meta.name : null;
    const thumb = vrm.meta && vrm.meta.thumbnailImage;
    out.thumbnail = thumb ? [thumb.naturalWidth || thumb.width, thumb.naturalHeight || thumb.height] : null;
    const mats = new Set();
    root.traverse((o) => { if (o.material) [].concat(o.material).forEach((m) => mats.add(m)); });
    out.mtoonMaterials = [...mats].filter((m) => m.isMToonMaterial).length;
    out.materials = mats.size;
    vrm.update(0);
    armBone = vrm.humanoid.getNormalizedBoneNode('leftUpperArm');
    vrm.humanoid.getRawBoneNode('head').getWorldPosition(headPos);
  } else {
    const bones = skinned[0].skeleton.bones;
    out.boneNames = bones.map((b) => b.name);
    armBone = bones.find((b) => b.name === 'LeftArm');
    bones.find((b) => b.name === 'Head').getWorldPosition(headPos);
  }
  const h = box.max.y;
  const body = new THREE.PerspectiveCamera(30, W / H, 0.1, 20);
  body.position.set(0, h * 0.52, h * 2.0);
  body.lookAt(0, h * 0.5, 0);
  const face = new THREE.PerspectiveCamera(30, W / H, 0.05, 10);
  face.position.set(0, headPos.y + 0.08, headPos.z + 0.65);
  face.lookAt(0, headPos.y + 0.06, headPos.z);

  const a0 = frame(scene, body);
  out.foregroundPixels = foreground(a0);
  out.shotBody = shot();
  // pose an arm: the left upper arm down by 70 degrees
  armBone.rotation.z = -70 * Math.PI / 180;
  if (vrm) vrm.update(0);
  root.updateMatrixWorld(true);
  const a1 = frame(scene, body);
  out.armChangedPixels = diff(a0, a1);
  out.shotPosed = shot();
  // set a viseme
  const f0 = frame(scene, face);
  out.shotFace = shot();
  if (vrm) {
    vrm.expressionManager.setValue('aa', 1.0);
    vrm.update(0);
  } else {
    skinned.forEach((m) => {
      const i = m.morphTargetDictionary ? m.morphTargetDictionary['viseme_aa'] : undefined;
      if (i !== undefined) m.morphTargetInfluences[i] = 1.0;
    });
  }
  const f1 = frame(scene, face);
  out.visemeChangedPixels = diff(f0, f1);
  out.shotViseme = shot();
  if (vrm && vrm.firstPerson) {
    // the wearer's view (last: setup() moves meshes onto the first/third-person layers): which
    // meshes a first-person camera sees, and the head-skinned triangles it no longer sees
    vrm.firstPerson.setup();
    const eye = new THREE.Layers();
    eye.set(0);
    eye.enable(vrm.firstPerson.firstPersonOnlyLayer);
    const seen = [], hidden = [];
    let seenTris = 0, allTris = 0;
    root.traverse((o) => {
      if (!o.isMesh) return;
      const tris = o.geometry.index ? o.geometry.index.count / 3 : 0;
      if (o.layers.test(eye)) { seen.push(o.name); seenTris += tris; } else { hidden.push(o.name); }
      if (!o.layers.isEnabled(vrm.firstPerson.firstPersonOnlyLayer)) allTris += tris;
    });
    out.firstPersonSeen = seen;
    out.firstPersonHidden = hidden;
    out.firstPersonTriangles = seenTris;
    out.thirdPersonTriangles = allTris;
  }
  out.ok = out.foregroundPixels > 1000 && out.armChangedPixels > 200 && out.visemeChangedPixels > 50 &&
    (!vrm || (out.missingBones.length === 0 && out.missingPresets.length === 0));
  return out;
}

async function main() {
  const params = new URLSearchParams(location.search);
  const files = (params.get('files') || '').split(',').filter(Boolean);
  const results = [];
  for (const f of files) {
    try {
      results.push(await check(f));
    } catch (err) {
      results.push({ url: f, ok: false, error: String(err && err.stack ? err.stack : err) });
    }
  }
  const gl = renderer.getContext();
  const dbg = gl.getExtension('WEBGL_debug_renderer_info');
  window.__result = { renderer: dbg ? gl.getParameter(dbg.UNMASKED_RENDERER_WEBGL) : 'unknown', results };
  window.__done = true;
}
main().catch((err) => { window.__result = { error: String(err) }; window.__done = true; });
