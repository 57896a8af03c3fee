// The 3D view of the patient: the figure of src/figure.js (head, torso, the resting arm,
// and the sensed arm's upper arm, forearm and hand driven by the streamed segment
// orientations), an orbit camera that starts at the view showing the exercise's plane.
// See src/frames.js for the frame conversion; this file places the meshes and renders.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { segmentsFromAngles } from './fk.js';
import { armPose, enuToThreeQuat, headingCorrection, quatNormalize } from './frames.js';
import { buildFigure, cameraFor, viewForExercise, VIEWS } from './figure.js';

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
   * @param {{side?: 'right'|'left', label?: string, quality?: 'auto'|'full',
   *   view?: 'three_quarter'|'front'|'side'|'above', background?: number}} opts
   *   quality 'auto' (default) drops MSAA and high-DPI on a software renderer; 'full' keeps them;
   *   view: the camera's start (figure.js cameraFor; `three_quarter` by default)
   */
  constructor(container, opts = {}) {
    this.side = opts.side === 'left' ? 'left' : 'right';
    this.container = container;
    this.heading = null; // fixed on the first sample of a stream, reset by faceCamera()
    const lean = opts.quality !== 'full' && isSoftwareRenderer();
    this.renderer = new THREE.WebGLRenderer({ antialias: !lean, powerPreference: 'high-performance' });
    this.renderer.setPixelRatio(lean ? 1 : Math.min(window.devicePixelRatio || 1, 2));
    this.lean = lean;
    this.background = opts.background ?? 0x10151c;
    this.renderer.setClearColor(this.background);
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
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.enableDamping = false;
    this.view = VIEWS.includes(opts.view) ? opts.view : 'three_quarter';
    this.#placeCamera();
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
    const figure = buildFigure(this.side);
    for (const g of Object.values(figure)) this.body.add(g);
    return figure;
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
    this.#placeCamera();
  }

  /** Moves the camera to a named view (figure.js cameraFor). */
  setView(view) {
    this.view = VIEWS.includes(view) ? view : 'three_quarter';
    this.#placeCamera();
  }

  /** Moves the camera to the view that shows the exercise's plane of movement. */
  showExercise(exercise) {
    this.setView(viewForExercise(exercise));
  }

  #placeCamera() {
    const { position, target } = cameraFor(this.view, this.side);
    this.camera.position.set(...position);
    this.controls.target.set(...target);
    this.controls.update();
    this.dirty = true;
  }

  setOffline(offline) {
    this.renderer.setClearColor(offline ? 0x2a2a2a : this.background);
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
