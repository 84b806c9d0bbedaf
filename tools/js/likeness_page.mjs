// Renders one avatar (.vrm through three-vrm, or .glb) as a consumer shows it — the viewer's default
// lighting (lighting.mjs) — through a calibrated pinhole camera given as OpenCV K, R, t (station =
// avatar frame: metres, +Y up, the subject faces +Z), cropped to a window of that camera's image by
// setViewOffset, so the render lines up pixel for pixel with the camera's photo. Also renders a
// three-quarter view, and an id pass: every material replaced by an unlit texture given by the
// caller (per material name), which tells where the face mask and the skin lie in the render.
// window.renderAvatar(job) resolves to PNG data URLs; window.__ready = true once loaded.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { VRMLoaderPlugin, VRMUtils } from '@pixiv/three-vrm';
import { addViewerLights, CLEAR_COLOUR } from './lighting.mjs';

const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
renderer.setPixelRatio(1);
document.body.appendChild(renderer.domElement);
const texLoader = new THREE.TextureLoader();

// OpenCV camera (x right, y down, z forward; x_cam = R x + t) → three.js camera (x right, y up,
// looking down −z), with the image window (x0, y0, w, h) in the camera's full image.
function calibratedCamera(cam, win) {
  const [W, H] = cam.image_size;
  const [[fx], [, fy], [cx0, cy0]] = [cam.K[0], cam.K[1], [cam.K[0][2], cam.K[1][2]]];
  const camera = new THREE.PerspectiveCamera(2 * Math.atan(H / (2 * fy)) * 180 / Math.PI, (W / H) * (fy / fx), 0.05, 20);
  const R = cam.R, t = cam.t;
  const C = new THREE.Vector3(
    -(R[0][0] * t[0] + R[1][0] * t[1] + R[2][0] * t[2]),
    -(R[0][1] * t[0] + R[1][1] * t[1] + R[2][1] * t[2]),
    -(R[0][2] * t[0] + R[1][2] * t[1] + R[2][2] * t[2]));
  const x = new THREE.Vector3(R[0][0], R[0][1], R[0][2]);
  const y = new THREE.Vector3(-R[1][0], -R[1][1], -R[1][2]);
  const z = new THREE.Vector3(-R[2][0], -R[2][1], -R[2][2]);
  camera.position.copy(C);
  camera.quaternion.setFromRotationMatrix(new THREE.Matrix4().makeBasis(x, y, z));
  // the principal point (cx0, cy0) is where three.js puts the image centre (W/2, H/2)
  camera.setViewOffset(W, H, win[0] - (cx0 - W / 2), win[1] - (cy0 - H / 2), win[2], win[3]);
  camera.updateMatrixWorld(true);
  return camera;
}

// The same camera turned by `yawDeg` about the vertical axis through `pivot`.
function turnedCamera(camera, pivot, yawDeg) {
  const c = camera.clone();
  const q = new THREE.Quaternion().setFromAxisAngle(new THREE.Vector3(0, 1, 0), yawDeg * Math.PI / 180);
  c.position.sub(pivot).applyQuaternion(q).add(pivot);
  c.quaternion.premultiply(q);
  c.updateMatrixWorld(true);
  return c;
}

async function loadTexture(url) {
  const tex = await texLoader.loadAsync(url);
  tex.flipY = false;                     // glTF's UV convention
  tex.colorSpace = THREE.SRGBColorSpace; // decoded to linear and encoded back on output: ids survive
  tex.magFilter = THREE.NearestFilter;
  tex.minFilter = THREE.NearestFilter;
  tex.generateMipmaps = false;
  return tex;
}

function materialKey(name, idMaterials) {
  const n = (name || '').toLowerCase();
  return Object.keys(idMaterials).find((k) => n === k || n.startsWith(k)) || 'other';
}

window.renderAvatar = async function renderAvatar(job) {
  const loader = new GLTFLoader();
  loader.register((parser) => new VRMLoaderPlugin(parser));
  const gltf = await loader.loadAsync(job.url);
  const vrm = gltf.userData.vrm || null;
  const root = vrm ? vrm.scene : gltf.scene;
  const scene = addViewerLights(new THREE.Scene());
  scene.add(root);
  root.traverse((o) => { o.frustumCulled = false; });
  if (vrm) vrm.update(0);
  root.updateMatrixWorld(true);
  const head = new THREE.Vector3();
  if (vrm) vrm.humanoid.getRawBoneNode('head').getWorldPosition(head);
  else root.getObjectByName('Head').getWorldPosition(head);

  const [ow, oh] = job.out_size;
  renderer.setSize(ow, oh);
  const camera = calibratedCamera(job.camera, job.window);
  const out = { url: job.url, isVrm: !!vrm, head: head.toArray() };
  renderer.setClearColor(CLEAR_COLOUR, 1);
  renderer.render(scene, camera);
  out.front = renderer.domElement.toDataURL('image/png');
  renderer.render(scene, turnedCamera(camera, head, job.three_quarter_deg || 35));
  out.threeQuarter = renderer.domElement.toDataURL('image/png');

  // id pass: unlit caller-given textures per material, black background
  const ids = {};
  for (const [k, url] of Object.entries(job.id_textures || {})) ids[k] = new THREE.MeshBasicMaterial({ map: await loadTexture(url) });
  ids.other = new THREE.MeshBasicMaterial({ color: new THREE.Color().setRGB(0, 0, job.other_id_blue / 255, THREE.SRGBColorSpace) });
  // each id material drawn on the sides its material is (the hair's cards are double-sided: an
  // id material on their front side only left their back faces out, and the skin behind showed
  // in the id pass where the render shows hair)
  const bySide = new Map();
  const idFor = (m) => {
    const base = ids[materialKey(m && m.name, job.id_textures || {})] || ids.other;
    const side = m && m.side !== undefined ? m.side : THREE.FrontSide;
    const key = `${base.uuid}:${side}`;
    if (!bySide.has(key)) { const c = base.clone(); c.side = side; bySide.set(key, c); }
    return bySide.get(key);
  };
  const saved = [];
  root.traverse((o) => {
    if (!o.isMesh) return;
    saved.push([o, o.material]);
    o.material = Array.isArray(o.material) ? o.material.map(idFor) : idFor(o.material);
  });
  renderer.setClearColor(0x000000, 1);
  renderer.render(scene, camera);
  out.id = renderer.domElement.toDataURL('image/png');
  for (const [o, m] of saved) o.material = m;
  Object.values(ids).forEach((m) => { if (m.map) m.map.dispose(); m.dispose(); });
  bySide.forEach((m) => m.dispose());
  scene.remove(root);
  if (vrm) VRMUtils.deepDispose(root);
  const gl = renderer.getContext();
  const dbg = gl.getExtension('WEBGL_debug_renderer_info');
  out.renderer = dbg ? gl.getParameter(dbg.UNMASKED_RENDERER_WEBGL) : 'unknown';
  return out;
};
window.__ready = true;
