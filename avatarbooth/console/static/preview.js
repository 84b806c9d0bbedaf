// The console's 3-D preview: one avatar (.vrm through @pixiv/three-vrm, or a plain .glb) turning slowly
// under a soft light. Imported on demand by console.js; state for tests in container.dataset.state
// ("loading" | "ready" | "error") and window.__consolePreview.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { VRMLoaderPlugin, VRMUtils } from '@pixiv/three-vrm';

const BG = 0x22262b;
const FLOOR = 0x30353b;
const TURN_RAD_PER_S = 0.45;

export class Preview {
  constructor(container) {
    this.container = container;
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.renderer.setClearColor(BG, 1);
    this.renderer.outputColorSpace = THREE.SRGBColorSpace;
    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(28, 3 / 4, 0.05, 50);
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x3a3f45, 2.2));
    const key = new THREE.DirectionalLight(0xffffff, 2.0);
    key.position.set(1.2, 2.5, 2.5);
    this.scene.add(key);
    const floor = new THREE.Mesh(new THREE.CircleGeometry(0.7, 48), new THREE.MeshBasicMaterial({ color: FLOOR }));
    floor.rotation.x = -Math.PI / 2;
    this.scene.add(floor);
    this.turntable = new THREE.Group();
    this.scene.add(this.turntable);
    this.clock = new THREE.Clock();
    this.rotating = !window.matchMedia('(prefers-reduced-motion: reduce)').matches;
    this.vrm = null;
    this.current = null;
    this.frames = 0;
    container.replaceChildren(this.renderer.domElement);
    this.renderer.domElement.setAttribute('aria-hidden', 'true');
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
    window.__consolePreview = { state: 'empty', preview: this };
    this.renderer.setAnimationLoop(() => this.tick());
  }

  resize() {
    const w = Math.max(1, this.container.clientWidth), h = Math.max(1, this.container.clientHeight);
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }

  setState(state, extra = {}) {
    this.container.dataset.state = state;
    Object.assign(window.__consolePreview, { state, ...extra });
  }

  async show(url) {
    this.setState('loading', { url, error: null });
    const loader = new GLTFLoader();
    loader.register((parser) => new VRMLoaderPlugin(parser));
    let gltf;
    try {
      gltf = await loader.loadAsync(url);
    } catch (e) {
      this.setState('error', { error: String(e.message || e) });
      throw new Error(`cannot load ${url}: ${e.message || e}`);
    }
    if (this.current) {
      this.turntable.remove(this.current);
      if (this.vrm) VRMUtils.deepDispose(this.current);
    }
    const vrm = gltf.userData.vrm || null;
    const root = vrm ? vrm.scene : gltf.scene;
    if (vrm) VRMUtils.rotateVRM0(vrm);   // no-op for VRM 1.0; faces +Z either way
    root.traverse((o) => { o.frustumCulled = false; });
    this.vrm = vrm;
    this.current = root;
    this.turntable.rotation.y = 0;
    this.turntable.add(root);
    root.updateMatrixWorld(true);
    const box = new THREE.Box3().setFromObject(root);
    const size = box.getSize(new THREE.Vector3());
    const centre = box.getCenter(new THREE.Vector3());
    // frame the whole body: distance for the height at this field of view, a little margin
    const fov = THREE.MathUtils.degToRad(this.camera.fov);
    const fit = Math.max(size.y, size.x / this.camera.aspect) * 1.15;
    const dist = fit / 2 / Math.tan(fov / 2) + size.z;
    this.camera.position.set(0, centre.y + size.y * 0.05, dist);
    this.camera.lookAt(0, centre.y, 0);
    const info = { isVrm: !!vrm, height: size.y, bones: vrm ? Object.keys(vrm.humanoid.humanBones).length : 0,
      expressions: vrm ? vrm.expressionManager.expressions.length : 0, url };
    this.frames = 0;
    this.setState('ready', info);
    return info;
  }

  /** Turn idly (on) or stop facing the camera (off). */
  setRotating(on) {
    this.rotating = on;
    if (!on) this.turntable.rotation.y = 0;
  }

  tick() {
    const dt = Math.min(this.clock.getDelta(), 0.1);
    if (this.rotating && this.current) this.turntable.rotation.y += TURN_RAD_PER_S * dt;
    if (this.vrm) this.vrm.update(dt);
    this.renderer.render(this.scene, this.camera);
    this.frames += 1;
    window.__consolePreview.frames = this.frames;
  }

  /** Pixels of the last frame that differ from the background (a test's evidence that something drew). */
  foregroundPixels() {
    const gl = this.renderer.getContext();
    const w = gl.drawingBufferWidth, h = gl.drawingBufferHeight;
    const px = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
    const near = (i, c) => Math.abs(px[i] - (c >> 16)) + Math.abs(px[i + 1] - ((c >> 8) & 255)) + Math.abs(px[i + 2] - (c & 255)) <= 30;
    let n = 0;
    for (let i = 0; i < px.length; i += 4) if (!near(i, BG) && !near(i, FLOOR)) n++;
    return { foreground: n, total: w * h };
  }
}
