// The page `perfcap view` writes: plays the glTF embedded in it (a solved take, or the talking head) with
// a timeline, play/pause, frame step and speed. Bundled with three.js by esbuild into dist/viewer.js, so the
// page needs no network. window.perfcap is what the tests drive: ready, frames, fps, setFrame(k),
// jointPosition(name) -> [x, y, z] in metres (glTF world, Y up), morphWeight(name).
import * as THREE from "three";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";

const data = document.getElementById("perfcap-data");
const meta = JSON.parse(data.dataset.meta);
const bytes = Uint8Array.from(atob(data.textContent.trim()), (c) => c.charCodeAt(0));

const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(1);
const view = document.getElementById("view");
renderer.setSize(view.clientWidth, view.clientHeight);
view.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x202428);
scene.add(new THREE.HemisphereLight(0xffffff, 0x404040, 2.5));
const sun = new THREE.DirectionalLight(0xffffff, 1.5);
sun.position.set(2, 4, 3);
scene.add(sun);
scene.add(new THREE.GridHelper(10, 20, 0x555555, 0x333333));
const camera = new THREE.PerspectiveCamera(40, view.clientWidth / view.clientHeight, 0.01, 100);
const controls = new OrbitControls(camera, renderer.domElement);

const ui = {
  slider: document.getElementById("frame"), label: document.getElementById("label"),
  play: document.getElementById("play"), speed: document.getElementById("speed"),
};
const audio = document.getElementById("audio");  // the line's sound, when the page has it

// The observed markers, when the page has them: [frames, markers, 3] float32 metres, NaN where missing.
const markerData = document.getElementById("perfcap-markers");
const markers = markerData ? (() => {
  const raw = Uint8Array.from(atob(markerData.textContent.trim()), (c) => c.charCodeAt(0));
  const m = JSON.parse(markerData.dataset.meta);
  return { xyz: new Float32Array(raw.buffer), count: m.markers, names: m.names };
})() : null;
// A second result drawn beside the first (a baseline's solve of the same take), tinted, on the same clock.
const besideData = document.getElementById("perfcap-beside");
const beside = { mixer: null, action: null, root: null };

const state = { frame: 0, playing: false, mixer: null, action: null, root: null, last: 0, follow: null, at: null };

function frameCount() { return meta.frames; }

function show(k) {
  state.frame = Math.max(0, Math.min(frameCount() - 1, k));
  for (const m of [state, beside]) {
    if (m.mixer) {
      m.action.time = state.frame / meta.fps;  // frame k at k / fps s: glTF time 0 is frame 0
      m.mixer.update(0);
    }
  }
  if (beside.root) beside.root.updateMatrixWorld(true);
  state.root.updateMatrixWorld(true);
  if (markers) {  // the frame's observed markers; a missing one is parked out of sight
    const f = Math.round(state.frame), geo = state.markerPoints.geometry;
    const pos = geo.attributes.position, col = geo.attributes.color;
    for (let i = 0; i < markers.count; i++) {
      const o = (f * markers.count + i) * 3;
      const x = markers.xyz[o];
      if (Number.isNaN(x)) pos.setXYZ(i, 0, -1000, 0);
      else pos.setXYZ(i, x, markers.xyz[o + 1], markers.xyz[o + 2]);
      const u = markerUsed(f, i);  // orange: used by the solve; red: seen but dropped; grey: not known
      col.setXYZ(i, ...(u === null ? [0.7, 0.7, 0.7] : u ? [1.0, 0.6, 0.2] : [1.0, 0.1, 0.1]));
    }
    pos.needsUpdate = true;
    col.needsUpdate = true;
  }
  if (state.follow && state.at) {  // the camera keeps its offset from the moving root: a walking take stays in view
    const p = state.follow.getWorldPosition(new THREE.Vector3());
    const d = p.clone().sub(state.at);
    camera.position.add(d);
    controls.target.add(d);
    state.at = p;
  }
  ui.slider.value = String(Math.round(state.frame));
  ui.label.textContent = `frame ${Math.round(state.frame)} / ${frameCount() - 1} (${(state.frame / meta.fps).toFixed(2)} s)`;
  renderer.render(scene, camera);
}

function tick(now) {
  if (state.playing) {
    let k;
    if (audio && !audio.paused) {
      k = audio.currentTime * meta.fps;  // the sound is the clock: the face stays on its syllables
    } else {
      k = state.frame + ((now - state.last) / 1000) * meta.fps * parseFloat(ui.speed.value);
    }
    if (k > frameCount() - 1) k = 0;
    show(k);
  }
  state.last = now;
  renderer.render(scene, camera);
  if (state.playing) requestAnimationFrame(tick);  // idle, the page draws only when something changes
}

// Which observed markers the solve used, from the scene's extras (perfcap body solve -o take.glb).
const used = { bits: null, index: null, m: 0 };
function markerUsed(f, i) {
  if (!used.bits || used.index[i] < 0) return null;
  const b = f * used.m + used.index[i];
  return (used.bits[b >> 3] >> (7 - (b & 7))) & 1 ? true : false;
}

// Error colours: a sphere on each joint of the report, green at <= 10 mm mean error, red at >= 50 mm.
function errorColor(mm) {
  const t = Math.max(0, Math.min(1, (mm - 10) / 40));
  return new THREE.Color().setHSL((1 - t) / 3, 0.9, 0.5);
}

new GLTFLoader().parse(bytes.buffer, "", (gltf) => {
  state.root = gltf.scene;
  scene.add(gltf.scene);
  state.jointColors = {};
  for (const [name, mm] of Object.entries(meta.joint_error_mm || {})) {
    const joint = gltf.scene.getObjectByName(name);
    if (!joint) continue;
    const c = errorColor(mm);
    const ball = new THREE.Mesh(new THREE.SphereGeometry(0.025, 12, 8), new THREE.MeshBasicMaterial({ color: c }));
    joint.add(ball);  // rides with its joint
    state.jointColors[name] = [c.r, c.g, c.b];
  }
  const info = gltf.scene.userData.perfcap_markers;
  if (markers && info) {
    used.bits = Uint8Array.from(atob(info.used), (c) => c.charCodeAt(0));
    used.m = info.names.length;
    const where = Object.fromEntries(info.names.map((n, k) => [n.toUpperCase(), k]));
    used.index = markers.names.map((n) => where[n.split(":").pop().trim().toUpperCase()] ?? -1);
  }
  if (markers) {
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.BufferAttribute(new Float32Array(markers.count * 3), 3));
    g.setAttribute("color", new THREE.BufferAttribute(new Float32Array(markers.count * 3), 3));
    state.markerPoints = new THREE.Points(g, new THREE.PointsMaterial({ vertexColors: true, size: 0.03 }));
    state.markerPoints.frustumCulled = false;
    scene.add(state.markerPoints);
  }
  if (gltf.animations.length) {
    state.mixer = new THREE.AnimationMixer(gltf.scene);
    state.action = state.mixer.clipAction(gltf.animations[0]);
    state.action.play();
    state.action.paused = true;  // the page sets the time; the mixer only evaluates it
    const moving = gltf.animations[0].tracks.find((t) => t.name.endsWith(".position"));
    if (moving) state.follow = gltf.scene.getObjectByName(moving.name.slice(0, -".position".length));
  }
  show(0);
  const box = new THREE.Box3().setFromObject(gltf.scene);
  const c = box.getCenter(new THREE.Vector3());
  const size = box.getSize(new THREE.Vector3()).length() || 1;
  camera.position.set(c.x, c.y + size * 0.2, c.z + size * 1.6);
  controls.target.copy(c);
  if (state.follow) state.at = state.follow.getWorldPosition(new THREE.Vector3());
  ui.slider.max = String(frameCount() - 1);
  ui.slider.oninput = () => { state.playing = false; ui.play.textContent = "play"; show(parseFloat(ui.slider.value)); };
  ui.play.onclick = () => {
    state.playing = !state.playing;
    if (state.playing) { state.last = performance.now(); requestAnimationFrame(tick); }
    ui.play.textContent = state.playing ? "pause" : "play";
    if (audio) {
      if (state.playing) {
        audio.currentTime = state.frame / meta.fps;
        audio.playbackRate = parseFloat(ui.speed.value);
        audio.play().catch(() => {});  // a browser may refuse sound without a click; the face plays on
      } else audio.pause();
    }
  };
  document.getElementById("prev").onclick = () => show(Math.round(state.frame) - 1);
  document.getElementById("next").onclick = () => show(Math.round(state.frame) + 1);
  window.perfcap = {
    ready: true, frames: frameCount(), fps: meta.fps, title: meta.title,
    audioSeconds: () => (audio ? audio.duration : null),
    jointColor: (name) => state.jointColors[name] || null,  // linear RGB 0..1 of its error sphere
    besideJointPosition: (name) => {  // in the baseline's own frame (before the page's offset)
      const o = beside.root && beside.root.getObjectByName(name);
      if (!o) return null;
      const p = o.getWorldPosition(new THREE.Vector3());
      return [p.x - beside.root.position.x, p.y - beside.root.position.y, p.z - beside.root.position.z];
    },
    markerUsed: (i) => markerUsed(Math.round(state.frame), i),
    markerPosition: (i) => {  // the i-th observed marker as drawn now, null where missing
      if (!markers) return null;
      const p = state.markerPoints.geometry.attributes.position;
      return p.getY(i) === -1000 ? null : [p.getX(i), p.getY(i), p.getZ(i)];
    },
    setFrame: (k) => show(k),
    frame: () => state.frame,
    jointPosition: (name) => {
      const o = state.root.getObjectByName(name);
      return o ? o.getWorldPosition(new THREE.Vector3()).toArray() : null;
    },
    morphWeight: (name) => {
      let w = null;
      state.root.traverse((o) => {
        if (o.morphTargetDictionary && name in o.morphTargetDictionary) w = o.morphTargetInfluences[o.morphTargetDictionary[name]];
      });
      return w;
    },
  };
  if (besideData) {
    const b = Uint8Array.from(atob(besideData.textContent.trim()), (c) => c.charCodeAt(0));
    new GLTFLoader().parse(b.buffer, "", (g) => {
      beside.root = g.scene;
      g.scene.position.x = parseFloat(besideData.dataset.offset);  // metres to the side, so both are seen
      g.scene.traverse((o) => { if (o.isMesh) o.material = new THREE.MeshStandardMaterial({ color: 0x66aaff }); });
      scene.add(g.scene);
      if (g.animations.length) {
        beside.mixer = new THREE.AnimationMixer(g.scene);
        beside.action = beside.mixer.clipAction(g.animations[0]);
        beside.action.play();
        beside.action.paused = true;
      }
      show(state.frame);
      window.perfcap.besideReady = true;
    }, (err) => { console.error("perfcap view: cannot read the second glTF:", err); });
  }
  controls.addEventListener("change", () => renderer.render(scene, camera));
  renderer.render(scene, camera);
}, (err) => { console.error("perfcap view: cannot read the glTF:", err); });
