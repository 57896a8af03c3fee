// The 3D upper body: thorax, head, the resting arm, and the sensed arm (upper arm,
// forearm, hand) driven by the streamed segment orientations. See src/frames.js for the
// frame conversion; this file only builds meshes and renders.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { segmentsFromAngles } from './fk.js';
import { armPose, BODY, enuToThreeQuat, headingCorrection, quatNormalize } from './frames.js';

const SKIN = 0xe8b894;
const SHIRT = 0x3b6ea5;
const ARM = 0xf28c28; // the sensed arm stands out from the body

let software = null;
/**
 * Whether WebGL runs on a CPU rasteriser (SwiftShader, llvmpipe): there, 4x MSAA and
 * high-DPI canvases multiply the per-frame raster work, so the view drops both. Probed
 * once with a throw-away context. Firefox reports the renderer in RENDERER itself;
 * Chromium only through WEBGL_debug_renderer_info.
 */
export function isSoftwareRenderer() {
  if (software !== null) return software;
  software = false;
  try {
    const gl = document.createElement('canvas').getContext('webgl2') || document.createElement('canvas').getContext('webgl');
    if (!gl) return software;
    let r = String(gl.getParameter(gl.RENDERER));
    if (/^WebKit/i.test(r)) {
      const ext = gl.getExtension('WEBGL_debug_renderer_info');
      if (ext) r = String(gl.getParameter(ext.UNMASKED_RENDERER_WEBGL));
    }
    software = /swiftshader|llvmpipe|softpipe|software/i.test(r);
    const lose = gl.getExtension('WEBGL_lose_context');
    if (lose) lose.loseContext();
  } catch {
    software = false;
  }
  return software;
}

export class ArmView {
  /**
   * @param {HTMLElement} container element the canvas fills
   * @param {{side?: 'right'|'left', label?: string, quality?: 'auto'|'full'}} opts
   *   quality 'auto' (default) drops MSAA and high-DPI on a software renderer; 'full' keeps them
   */
  constructor(container, opts = {}) {
    this.side = opts.side === 'left' ? 'left' : 'right';
    this.container = container;
    this.heading = null; // fixed on the first sample of a stream, reset by faceCamera()
    const lean = opts.quality !== 'full' && isSoftwareRenderer();
    this.renderer = new THREE.WebGLRenderer({ antialias: !lean, powerPreference: 'high-performance' });
    this.renderer.setPixelRatio(lean ? 1 : Math.min(window.devicePixelRatio || 1, 2));
    this.lean = lean;
    this.renderer.setClearColor(0x10151c);
    const canvas = this.renderer.domElement;
    canvas.setAttribute('role', 'img');
    canvas.setAttribute('aria-label', opts.label || `3D view of the patient's ${this.side} arm`);
    canvas.tabIndex = 0; // keyboard orbit (OrbitControls listens to keys on it)
    canvas.className = 'arm-canvas';
    container.appendChild(canvas);

    this.scene = new THREE.Scene();
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x334455, 2.2));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6);
    sun.position.set(1.5, 3, 2);
    this.scene.add(sun);
    const grid = new THREE.GridHelper(3, 12, 0x445566, 0x2a3440);
    this.scene.add(grid);

    this.camera = new THREE.PerspectiveCamera(40, 1, 0.05, 20);
    this.camera.position.set(0.3, 1.35, 1.9);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.target.set(0, 1.1, 0);
    this.controls.enableDamping = false;
    this.controls.update();
    // keyboard orbit (WCAG 2.1.1): arrows turn the view around the body, +/- zoom
    canvas.addEventListener('keydown', (ev) => {
      const step = Math.PI / 24;
      const turn = { ArrowLeft: [-step, 0, 1], ArrowRight: [step, 0, 1], ArrowUp: [0, -step, 1], ArrowDown: [0, step, 1], '+': [0, 0, 0.9], '=': [0, 0, 0.9], '-': [0, 0, 1.1] }[ev.key];
      if (!turn) return;
      ev.preventDefault();
      const offset = this.camera.position.clone().sub(this.controls.target);
      const s = new THREE.Spherical().setFromVector3(offset);
      s.theta += turn[0];
      s.phi = Math.min(Math.PI - 0.1, Math.max(0.1, s.phi + turn[1]));
      s.radius = Math.min(6, Math.max(0.6, s.radius * turn[2]));
      this.camera.position.copy(this.controls.target).add(new THREE.Vector3().setFromSpherical(s));
      this.controls.update();
      this.dirty = true;
    });
    this.controls.addEventListener('change', () => { this.dirty = true; });

    this.body = new THREE.Group();
    this.scene.add(this.body);
    this.segments = this.#buildBody();
    // until the first sample: the calibration pose (all joint angles 0), facing the camera
    this.setSegments(segmentsFromAngles({}, this.side));
    this.heading = null;
    this.dirty = true;
    this.resizeObserver = new ResizeObserver(() => this.resize());
    this.resizeObserver.observe(container);
    this.resize();
  }

  #buildBody() {
    const mat = (c) => new THREE.MeshStandardMaterial({ color: c, roughness: 0.7 });
    const skin = mat(SKIN), shirt = mat(SHIRT), arm = mat(ARM);
    const sideSign = this.side === 'left' ? -1 : 1;
    // Thorax group: origin between the shoulders, segment frame axes (X anterior, Y up, Z right).
    const thorax = new THREE.Group();
    const torso = new THREE.Mesh(new THREE.BoxGeometry(0.2, BODY.thoraxHeight, 0.34), shirt);
    torso.position.set(0, -BODY.thoraxHeight / 2 + 0.02, 0);
    thorax.add(torso);
    const head = new THREE.Mesh(new THREE.SphereGeometry(0.1, 24, 16), skin);
    head.position.set(0.01, 0.22, 0);
    thorax.add(head);
    const neck = new THREE.Mesh(new THREE.CylinderGeometry(0.045, 0.05, 0.1, 12), skin);
    neck.position.set(0, 0.08, 0);
    thorax.add(neck);
    // the other arm, resting along the body (not sensed)
    const rest = this.#limb(BODY.upperArm + BODY.forearm, 0.04, mat(0x8a9bb0));
    rest.position.set(0, 0, -sideSign * BODY.shoulderHalfWidth);
    thorax.add(rest);
    const shoulderBall = new THREE.Mesh(new THREE.SphereGeometry(0.055, 16, 12), shirt);
    shoulderBall.position.set(0, 0, sideSign * BODY.shoulderHalfWidth);
    thorax.add(shoulderBall);
    this.body.add(thorax);

    const upper = this.#limb(BODY.upperArm, 0.045, arm);
    const fore = this.#limb(BODY.forearm, 0.038, arm);
    const hand = new THREE.Group();
    const palm = new THREE.Mesh(new THREE.BoxGeometry(0.03, BODY.hand * 0.6, 0.08), skin);
    palm.position.y = -BODY.hand * 0.3;
    hand.add(palm);
    // the thumb points anterior (+X) in the calibration pose: shows pronation/supination
    const thumb = new THREE.Mesh(new THREE.BoxGeometry(0.06, 0.02, 0.02), skin);
    thumb.position.set(0.035, -BODY.hand * 0.18, 0);
    hand.add(thumb);
    const fingers = new THREE.Mesh(new THREE.BoxGeometry(0.025, BODY.hand * 0.4, 0.075), skin);
    fingers.position.y = -BODY.hand * 0.8;
    hand.add(fingers);
    for (const g of [upper, fore, hand]) this.body.add(g);
    return { thorax, upper_arm: upper, forearm: fore, hand };
  }

  /** A limb along its -Y axis from the group's origin (the proximal joint). */
  #limb(length, radius, material) {
    const g = new THREE.Group();
    const m = new THREE.Mesh(new THREE.CapsuleGeometry(radius, Math.max(0.01, length - 2 * radius), 6, 14), material);
    m.position.y = -length / 2;
    g.add(m);
    return g;
  }

  /**
   * Applies one sample's segment orientations (w, x, y, z; segment -> ENU world).
   * @returns {boolean} false if the sample was unusable (kept the previous pose)
   */
  setSegments(segmentsEnu) {
    if (!this.heading) {
      const qt = quatNormalize(segmentsEnu.thorax);
      if (!qt) return false;
      this.heading = headingCorrection(enuToThreeQuat(qt));
    }
    const pose = armPose(segmentsEnu, this.side, this.heading);
    if (!pose) return false;
    for (const [name, obj] of Object.entries(this.segments)) {
      const { p, q } = pose[name];
      obj.position.set(p[0], p[1], p[2]);
      obj.quaternion.set(q[1], q[2], q[3], q[0]); // (x, y, z, w), as toThreeOrder
    }
    this.dirty = true;
    return true;
  }

  /** Turn the body so the patient faces the default camera again (next sample). */
  faceCamera() {
    this.heading = null;
    this.camera.position.set(0.3, 1.35, 1.9);
    this.controls.target.set(0, 1.1, 0);
    this.controls.update();
  }

  setOffline(offline) {
    this.renderer.setClearColor(offline ? 0x2a2a2a : 0x10151c);
    this.dirty = true;
  }

  resize() {
    const w = Math.max(1, this.container.clientWidth);
    const h = Math.max(1, this.container.clientHeight);
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.dirty = true;
  }

  /** Renders if anything changed; returns whether a frame was drawn. */
  render() {
    if (!this.dirty) return false;
    this.renderer.render(this.scene, this.camera);
    this.dirty = false;
    return true;
  }

  dispose() {
    this.resizeObserver.disconnect();
    this.controls.dispose();
    this.scene.traverse((o) => {
      if (o.geometry) o.geometry.dispose();
      if (o.material) o.material.dispose();
    });
    this.renderer.dispose();
    this.renderer.domElement.remove();
  }
}
