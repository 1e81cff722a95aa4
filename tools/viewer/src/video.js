// The page `perfcap view video.mp4 --landmarks L` writes: the video with its tracked landmarks drawn over
// it, frame by frame. window.perfcap: ready, frames, fps, setFrame(k) (a promise: the video seeks),
// frame(), landmark(i) -> [x, y] pixels of the current frame (null where lost).
const data = document.getElementById("perfcap-landmarks");
const meta = JSON.parse(data.dataset.meta);
const raw = Uint8Array.from(atob(data.textContent.trim()), (c) => c.charCodeAt(0));
const pts = new Float32Array(raw.buffer);  // [rows, points, 2] pixels, NaN where lost
const row = new Map(meta.frame_index.map((f, r) => [f, r]));
const video = document.getElementById("video");
const canvas = document.getElementById("overlay");
const ctx = canvas.getContext("2d");
const ui = {
  slider: document.getElementById("frame"), label: document.getElementById("label"),
  play: document.getElementById("play"), speed: document.getElementById("speed"),
};
let current = 0;

function frameOf(t) { return Math.min(meta.frames - 1, Math.floor(t * meta.fps + 1e-3)); }

function draw() {
  current = frameOf(video.currentTime);
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const r = row.get(current);
  ctx.fillStyle = "#33ff66";
  if (r !== undefined) {
    for (let i = 0; i < meta.points; i++) {
      const x = pts[(r * meta.points + i) * 2], y = pts[(r * meta.points + i) * 2 + 1];
      if (!Number.isNaN(x)) ctx.fillRect(x - 1, y - 1, 3, 3);
    }
  }
  ui.slider.value = String(current);
  ui.label.textContent = `frame ${current} / ${meta.frames - 1} (${(current / meta.fps).toFixed(2)} s)`;
}

function loop() { draw(); if (!video.paused) video.requestVideoFrameCallback(loop); }

video.addEventListener("loadedmetadata", () => {
  canvas.width = video.videoWidth;
  canvas.height = video.videoHeight;
  ui.slider.max = String(meta.frames - 1);
  draw();
  window.perfcap = {
    ready: true, frames: meta.frames, fps: meta.fps,
    setFrame: (k) => new Promise((done) => {
      video.addEventListener("seeked", () => { draw(); done(current); }, { once: true });
      video.currentTime = (k + 0.5) / meta.fps;  // the middle of frame k: no rounding onto its neighbour
    }),
    frame: () => current,
    landmark: (i) => {
      const r = row.get(current);
      if (r === undefined) return null;
      const x = pts[(r * meta.points + i) * 2], y = pts[(r * meta.points + i) * 2 + 1];
      return Number.isNaN(x) ? null : [x, y];
    },
  };
});
video.addEventListener("seeked", draw);
ui.slider.oninput = () => { video.pause(); video.currentTime = (parseFloat(ui.slider.value) + 0.5) / meta.fps; };
ui.play.onclick = () => {
  if (video.paused) { video.playbackRate = parseFloat(ui.speed.value); video.play(); video.requestVideoFrameCallback(loop); }
  else video.pause();
  ui.play.textContent = video.paused ? "play" : "pause";
};
document.getElementById("prev").onclick = () => { video.pause(); video.currentTime = (current - 0.5) / meta.fps; };
document.getElementById("next").onclick = () => { video.pause(); video.currentTime = (current + 1.5) / meta.fps; };
