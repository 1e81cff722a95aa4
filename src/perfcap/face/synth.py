"""Synthetic faces for the image-to-rig network: sampled ICT heads rendered on the CPU with their exact
expression weights, head pose and landmarks.

A sample (:class:`Scene`) draws
- an identity (ICT's first 40 identity shapes, coefficients ~ N(0, 1), clipped at +-3),
- an expression the way faces move (:class:`ExpressionSampler`): mouth shapes from the speech stage's rules
  on random sentences, blinks and winks, gaze, brows, smiles (asymmetric ones too), frowns, sneers, jaw and
  mouth sideways, and a little sparse noise on everything,
- a camera: a webcam at arm's length (27-107 cm from the face, 45-75 deg field of view) or a head-mounted close-up
  (9-19 cm from the face, 70-100 deg, looking up at the face), the face anywhere in the middle of a 640x480 frame,
- a head pose (yaw ~ N(0, 22) deg, pitch ~ N(0, 12), roll ~ N(0, 8), clipped),
- skin albedo (pale to dark), mottling, brow and lip tints, short hair of any shade (or none), iris colour, and a key, fill and ambient light,
- a background: a patch of a real frame of ``franck.mp4`` outside the face, a plain colour, noise or a ramp.

Only a square window around the face is rendered (``WINDOW`` x the crop the tracker would take), at
``size`` pixels, with the camera's focal length and principal point moved into the window: the image is
exactly the part of the full frame a crop would see, at no cost for the rest.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from perfcap.face.crop import Crop, crop_from_points
from perfcap.face.pose import POSE_NAMES, Camera, head_matrix, to_camera
from perfcap.face.render import HeadMesh, Lighting, Posed, Renderer, vertex_normals

WINDOW = 1.3  # rendered window side / tracker crop side: room for the training crop jitter
FRAME = (640, 480)


@dataclass
class Scene:
    """Everything one render is made of. ``weights [53]`` ICT order, ``identity [K]``, ``angles_deg [3]``
    (yaw, pitch, roll), ``t_cm [3]`` camera frame, ``camera`` of the full frame."""

    weights: np.ndarray
    identity: np.ndarray
    angles_deg: np.ndarray
    t_cm: np.ndarray
    camera: Camera
    lighting: Lighting
    skin: np.ndarray
    brow: np.ndarray
    lip: np.ndarray
    iris: np.ndarray
    mottle_seed: int
    background: str
    hair: np.ndarray | None = None
    hairline_cm: float = 8.0


def speech_mouth_pool(n_sentences: int = 150, fps: float = 30.0, seed: int = 0) -> tuple[list[str], np.ndarray]:
    """Mouth shapes the speech rules make on random English sentences (espeak-ng's phone timings):
    ``(names, values [frames, C])`` in the speech stage's control set (ICT spelling)."""
    from perfcap.speech.controls import CONTROLS
    from perfcap.speech.data import sentences
    from perfcap.speech.phonemes import espeak_synth
    from perfcap.speech.rules import curves_from_phones

    rows = []
    for text in sentences("en", limit=n_sentences, seed=seed):
        _, _, phones = espeak_synth(text)
        rows.append(curves_from_phones(phones, fps=fps))
    return list(CONTROLS), np.concatenate(rows).astype(np.float32)


class ExpressionSampler:
    """Sparse, correlated expression weights ``[53]`` (ICT order) in 0..1.

    ``teeth``: the share of smiles that part the lips over the teeth the way a broad smile does, by the
    upper lip raised (``mouthUpperUp``) and the lower lip lowered, the jaw barely open. Without them a
    network can only read lips parted in a smile as ``jawOpen`` (on a real broad smile it read 0.35 where
    MediaPipe reads 0.1 and ``mouthUpperUp`` 0.8). At 0 no draw is made for it, so a seed gives the faces it
    gave before the option (the validation and test renders of the rig's cards)."""

    def __init__(self, names: list[str], mouth: tuple[list[str], np.ndarray] | None = None, teeth: float = 0.0):
        self.names = names
        self.teeth = teeth
        self.ix = {n: i for i, n in enumerate(names)}
        self.mouth_names, self.mouth = mouth if mouth is not None else ([], np.zeros((0, 0)))
        self.mouth_cols = [self.ix[n] for n in self.mouth_names]

    def _pair(self, w: np.ndarray, base: str, v: float, rng: np.random.Generator, asym: float = 0.15) -> None:
        """Set ``base_L``/``base_R`` to ``v``, one side scaled down now and then (asymmetric faces)."""
        a = np.array([v, v])
        if rng.random() < asym:
            a[rng.integers(2)] *= rng.uniform(0, 0.6)
        else:
            a *= rng.uniform(0.85, 1.0, 2)
        w[self.ix[base + "_L"]] = max(w[self.ix[base + "_L"]], a[0])
        w[self.ix[base + "_R"]] = max(w[self.ix[base + "_R"]], a[1])

    def __call__(self, rng: np.random.Generator) -> np.ndarray:
        w = np.zeros(len(self.names), np.float32)
        u = rng.random()
        if u < 0.55 and len(self.mouth):  # speech
            w[self.mouth_cols] = self.mouth[rng.integers(len(self.mouth))] * rng.uniform(0.7, 1.5)
        elif u < 0.8:  # a mouth shape of a few random controls
            mouth = [n for n in self.names if n.startswith(("mouth", "jaw"))]
            for n in rng.choice(mouth, rng.integers(1, 4), replace=False):
                w[self.ix[n]] = rng.uniform(0.2, 1.0)
            if rng.random() < 0.5:
                w[self.ix["jawOpen"]] = rng.uniform(0, 1)
        if rng.random() < 0.3:  # smile, with the cheeks and eyes that go with it
            s = rng.uniform(0.2, 1.0)
            self._pair(w, "mouthSmile", s, rng, asym=0.25)
            self._pair(w, "cheekSquint", s * rng.uniform(0, 0.8), rng)
            if rng.random() < 0.5:
                self._pair(w, "eyeSquint", s * rng.uniform(0, 0.6), rng)
            if self.teeth and rng.random() < self.teeth:
                self._pair(w, "mouthUpperUp", s * rng.uniform(0.4, 1.0), rng)
                self._pair(w, "mouthLowerDown", s * rng.uniform(0, 0.7), rng)
                w[self.ix["jawOpen"]] = min(w[self.ix["jawOpen"]], rng.uniform(0, 0.1))
        if rng.random() < 0.1:
            self._pair(w, "mouthFrown", rng.uniform(0.2, 1.0), rng)
        if rng.random() < 0.08:
            self._pair(w, "noseSneer", rng.uniform(0.2, 1.0), rng)
        if rng.random() < 0.08:
            self._pair(w, "cheekPuff", rng.uniform(0.2, 1.0), rng, asym=0.05)
        for a, b in (("jawLeft", "jawRight"), ("mouthLeft", "mouthRight")):
            if rng.random() < 0.1:
                w[self.ix[a if rng.random() < 0.5 else b]] = rng.uniform(0.1, 1.0)
        # eyes: open, half, closed, winks
        u = rng.random()
        if u < 0.35:
            self._pair(w, "eyeBlink", rng.uniform(0, 1), rng, asym=0.05)
        elif u < 0.45:
            self._pair(w, "eyeBlink", rng.uniform(0.8, 1), rng, asym=0.0)
        elif u < 0.52:
            w[self.ix["eyeBlink_L" if rng.random() < 0.5 else "eyeBlink_R"]] = rng.uniform(0.5, 1)
        if rng.random() < 0.12:
            self._pair(w, "eyeWide", rng.uniform(0.2, 1.0), rng)
        if rng.random() < 0.15:
            self._pair(w, "eyeSquint", rng.uniform(0.2, 1.0), rng)
        if rng.random() < 0.5:  # gaze: both eyes turn the same way (one looks in while the other looks out)
            h, v = rng.uniform(-1, 1), rng.uniform(-1, 1)
            if h > 0:  # towards the subject's left
                w[self.ix["eyeLookOut_L"]], w[self.ix["eyeLookIn_R"]] = h, h
            else:
                w[self.ix["eyeLookIn_L"]], w[self.ix["eyeLookOut_R"]] = -h, -h
            for side in "LR":
                w[self.ix[("eyeLookUp_" if v > 0 else "eyeLookDown_") + side]] = abs(v) * 0.8
        u = rng.random()  # brows
        if u < 0.25:
            b = rng.uniform(0.2, 1)
            self._pair(w, "browInnerUp", b, rng)
            self._pair(w, "browOuterUp", b * rng.uniform(0.3, 1.0), rng)
        elif u < 0.4:
            self._pair(w, "browDown", rng.uniform(0.2, 1), rng)
        elif u < 0.5:
            self._pair(w, "browInnerUp", rng.uniform(0.2, 1), rng)
        noise = rng.random(len(w)) < 0.03
        w[noise] = np.maximum(w[noise], rng.uniform(0, 0.5, int(noise.sum())))
        return np.clip(w, 0, 1)


class SceneSampler:
    """Draws :class:`Scene` s; ``backgrounds`` are real frames (RGB uint8) with their face boxes
    ``[x0, y0, x1, y1]`` (patches are taken outside them)."""

    def __init__(self, mesh: HeadMesh, mouth=None, backgrounds: list[tuple[np.ndarray, np.ndarray]] = (),
                 teeth: float = 0.0):
        self.mesh = mesh
        self.expr = ExpressionSampler(mesh.names, mouth, teeth)
        self.backgrounds = list(backgrounds)

    def __call__(self, rng: np.random.Generator) -> Scene:
        w, h = FRAME
        hmc = rng.random() < 0.1
        fov = rng.uniform(70, 100) if hmc else rng.uniform(45, 75)
        cam = Camera.default(w, h, fov)
        # z is the head origin's depth, 13 cm behind the face
        z = rng.uniform(22, 32) if hmc else float(np.exp(rng.uniform(np.log(40), np.log(120))))
        u, v = rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h
        t = np.array([(u - cam.cx) * z / cam.f_px, (v - cam.cy) * z / cam.f_px, z])
        ang = np.clip(rng.normal(0, [22, 12, 8]), [-65, -40, -30], [65, 40, 30])
        if hmc:  # the camera hangs below the face, looking up: the face seen chin-first, rarely turned
            ang = np.array([rng.normal(0, 6), rng.uniform(-30, -5), rng.normal(0, 4)])
        tone = rng.uniform(0, 1)
        skin = np.array([0.75, 0.55, 0.45]) * (1.0 - 0.8 * tone) * rng.uniform(0.9, 1.1, 3)
        brow = skin * rng.uniform(0.1, 0.6)
        lip = skin * np.array([1.0, 0.65, 0.7]) * rng.uniform(0.75, 1.05)
        iris = np.array([0.25, 0.13, 0.05]) * rng.uniform(0.2, 1.2) if rng.random() < 0.7 else rng.uniform(0.05, 0.5, 3)
        key = _unit(np.array([rng.uniform(-1, 1), rng.uniform(-1, 0.6), -rng.uniform(0.2, 1.2)]))
        fill = _unit(np.array([-key[0] + rng.normal(0, 0.3), rng.uniform(-0.5, 0.5), -rng.uniform(0.3, 1)]))
        light = Lighting(tuple(key), tuple(fill), rng.uniform(0.4, 1.1), rng.uniform(0.0, 0.4), rng.uniform(0.1, 0.45),
                         rng.uniform(0.0, 0.25), rng.uniform(8, 48))
        hair = None if rng.random() < 0.15 else np.array([0.12, 0.08, 0.05]) * rng.uniform(0.1, 2.5) * rng.uniform(0.8, 1.2, 3)
        kinds = ["real", "plain", "noise", "ramp"] if self.backgrounds else ["plain", "noise", "ramp"]
        p = [0.55, 0.15, 0.15, 0.15] if self.backgrounds else None
        return Scene(self.expr(rng), np.clip(rng.normal(0, 1, len(self.mesh.identity)), -3, 3).astype(np.float32),
                     ang, t, cam, light, skin, brow, lip, iris, int(rng.integers(2**31)), str(rng.choice(kinds, p=p)), hair, float(rng.uniform(6.5, 10.0)))


@dataclass
class Sample:
    """A rendered window: ``rgb [S, S, 3]`` uint8, ``landmarks [68, 2]`` window px, ``weights [53]``,
    ``pose [6]`` (:data:`POSE_NAMES`), ``camera`` of the window (f, cx, cy px)."""

    rgb: np.ndarray
    landmarks: np.ndarray
    weights: np.ndarray
    pose: np.ndarray
    camera: np.ndarray


def window_camera(cam: Camera, crop: Crop, size: int) -> Camera:
    """The camera that renders only the square ``crop`` window of ``cam``'s frame at ``size`` px."""
    s = size / crop.size
    left, top = crop.cx + 0.5 - crop.size / 2, crop.cy + 0.5 - crop.size / 2  # window edges, pixel-edge coords
    return Camera(cam.f_px * s, (cam.cx + 0.5 - left) * s - 0.5, (cam.cy + 0.5 - top) * s - 0.5, size, size)


def mottle(seed: int, mesh: HeadMesh) -> np.ndarray:
    """Low-frequency skin variation ``[V]`` around 1: a few random plane waves over the neutral head."""
    rng = np.random.default_rng(seed)
    k = rng.normal(0, 0.5, (4, 3))
    ph = rng.uniform(0, 2 * np.pi, 4)
    return (1 + 0.06 * np.sin(mesh.neutral @ k.T + ph).sum(1)).astype(np.float32)


def background(kind: str, size: int, rng: np.random.Generator, frames) -> np.ndarray:
    """A ``[size, size, 3]`` uint8 background of the given kind."""
    if kind == "real":
        img, box = frames[rng.integers(len(frames))]
        h, w = img.shape[:2]
        # the widest strip beside, above or below the face box
        strips = [(0, 0, int(box[0]), h), (int(box[2]), 0, w, h), (0, 0, w, int(box[1])), (0, int(box[3]), w, h)]
        x0, y0, x1, y1 = max(strips, key=lambda s: (s[2] - s[0]) * (s[3] - s[1]))
        side = int(min(x1 - x0, y1 - y0) * rng.uniform(0.5, 1.0))
        if side >= 8:
            px, py = rng.integers(x0, x1 - side + 1), rng.integers(y0, y1 - side + 1)
            patch = img[py:py + side, px:px + side]
            if rng.random() < 0.5:
                patch = patch[:, ::-1]
            return cv2.resize(np.ascontiguousarray(patch), (size, size), interpolation=cv2.INTER_LINEAR)
        kind = "plain"
    if kind == "plain":
        return np.full((size, size, 3), rng.uniform(0, 255, 3), np.uint8)
    if kind == "noise":
        r = int(rng.choice([4, 8, 16, 32, size]))
        n = cv2.resize(rng.uniform(0, 255, (r, r, 3)).astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
        return np.clip(n, 0, 255).astype(np.uint8)
    a = rng.uniform(0, 2 * np.pi)
    ramp = np.cos(a) * np.linspace(-1, 1, size)[None, :] + np.sin(a) * np.linspace(-1, 1, size)[:, None]
    c0, c1 = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
    return np.clip(c0 + (c1 - c0) * (ramp[..., None] + 1) / 2, 0, 255).astype(np.uint8)


def render_scene(scene: Scene, mesh: HeadMesh, renderer: Renderer, rng: np.random.Generator,
                 frames=()) -> Sample:
    """Render the window around the face of one scene (``renderer`` sized ``size x size``)."""
    size = renderer.w
    r = head_matrix(scene.angles_deg)
    v = to_camera(mesh.vertices(scene.weights, scene.identity), r, scene.t_cm).astype(np.float32)
    lm_full = scene.camera.project(v[mesh.landmarks])
    c = crop_from_points(lm_full)
    c = Crop(c.cx, c.cy, c.size * WINDOW, 0.0)  # upright window; the training crop adds the roll
    wcam = window_camera(scene.camera, c, size)
    alb = mesh.albedo(scene.skin, scene.brow, scene.lip, scene.iris, mottle(scene.mottle_seed, mesh), scene.hair,
                      scene.hairline_cm)
    rgb, alpha = renderer.draw(Posed(v, vertex_normals(v, mesh.triangles), alb), wcam, scene.lighting)
    bg = background(scene.background, size, rng, frames)
    out = np.where(alpha[..., None], rgb, bg)
    pose = np.concatenate([scene.angles_deg, scene.t_cm]).astype(np.float32)
    return Sample(out, wcam.project(v[mesh.landmarks]).astype(np.float32), scene.weights.astype(np.float32), pose,
                  np.array([wcam.f_px, wcam.cx, wcam.cy], np.float32))


def franck_backgrounds(n: int = 40) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` frames of ``franck.mp4`` spread over the video, with the face box of the shipped labels."""
    from perfcap.config import REPO_ROOT, shared_path
    from perfcap.face.labels import load_labels
    from perfcap.face.video import read_frames

    lab = load_labels(REPO_ROOT / "models" / "face" / "franck_labels.npz")
    idx = np.linspace(0, len(lab.frames) - 1, n).astype(int)
    fr, imgs = read_frames(shared_path("data", "face", "franck.mp4"), lab.frames[idx])
    out = []
    for k, img in zip(idx, imgs):
        p = lab.points[k]
        pad = 0.25 * (p[:, 0].max() - p[:, 0].min())
        # hair and neck lie outside the landmarks: pad the box so patches hold background only
        box = np.array([p[:, 0].min() - pad, p[:, 1].min() - 3 * pad, p[:, 0].max() + pad, img.shape[0]])
        out.append((img, np.clip(box, 0, [img.shape[1], img.shape[0]] * 2)))
    return out


def generate(n: int, seed: int, size: int = 144, mouth_sentences: int = 150, real_backgrounds: bool = True,
             progress: bool = False, teeth: float = 0.0) -> dict[str, np.ndarray]:
    """Render ``n`` samples (one process): ``{"images" [n, S, S, 3] uint8, "landmarks" [n, 68, 2],
    "weights" [n, 53], "pose" [n, 6], "camera" [n, 3], "names", "pose_names"}``; ``teeth``: the share of
    smiles that show the teeth (:class:`ExpressionSampler`)."""
    mesh = HeadMesh()
    frames = franck_backgrounds() if real_backgrounds else []
    sampler = SceneSampler(mesh, speech_mouth_pool(mouth_sentences, seed=seed), frames, teeth)
    renderer = Renderer(size, size, mesh.triangles)
    rng = np.random.default_rng(seed)
    out = {"images": np.zeros((n, size, size, 3), np.uint8), "landmarks": np.zeros((n, 68, 2), np.float32),
           "weights": np.zeros((n, 53), np.float32), "pose": np.zeros((n, 6), np.float32),
           "camera": np.zeros((n, 3), np.float32)}
    it = range(n)
    if progress:
        import sys

        from tqdm import tqdm

        it = tqdm(it, desc="face render", file=sys.stderr, mininterval=5.0)
    for i in it:
        s = render_scene(sampler(rng), mesh, renderer, rng, frames)
        out["images"][i], out["landmarks"][i], out["weights"][i] = s.rgb, s.landmarks, s.weights
        out["pose"][i], out["camera"][i] = s.pose, s.camera
    renderer.release()
    out["names"] = np.array(mesh.names)
    out["pose_names"] = np.array(POSE_NAMES)
    return out


def contact_sheet(images: np.ndarray, landmarks: np.ndarray | None = None, cols: int = 8) -> np.ndarray:
    """A grid of the first images ``[N, S, S, 3]`` (landmarks drawn when given) -> one RGB image."""
    n = len(images)
    rows = (n + cols - 1) // cols
    s = images.shape[1]
    sheet = np.zeros((rows * s, cols * s, 3), np.uint8)
    for i in range(n):
        img = images[i].copy()
        if landmarks is not None:
            for x, y in landmarks[i]:
                cv2.circle(img, (int(round(x)), int(round(y))), 1, (0, 255, 0), -1)
        r, c = divmod(i, cols)
        sheet[r * s:(r + 1) * s, c * s:(c + 1) * s] = img
    return sheet


def save_renders(data: dict[str, np.ndarray], out_dir: str | os.PathLike, pngs: bool = False,
                 inputs=()) -> list[Path]:
    """Write ``renders.npz`` (arrays as :func:`generate` returns them), ``contact_sheet.png`` (the first
    48 with landmarks) and, with ``pngs``, ``images/NNNNNN.png`` plus ``labels.csv`` (weights and pose
    per image). Returns the paths written."""
    from perfcap.anim.io import atomic_path

    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    written = []
    with atomic_path(d / "renders.npz", inputs) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **data)
    written.append(d / "renders.npz")
    sheet = contact_sheet(data["images"][:48], data["landmarks"][:48])
    with atomic_path(d / "contact_sheet.png", inputs) as tmp:
        cv2.imwrite(str(tmp), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    written.append(d / "contact_sheet.png")
    if pngs:
        (d / "images").mkdir(exist_ok=True)
        for i, img in enumerate(data["images"]):
            with atomic_path(d / "images" / f"{i:06d}.png", inputs) as tmp:
                cv2.imwrite(str(tmp), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        header = ["image"] + [str(n) for n in data["names"]] + [str(n) for n in data["pose_names"]]
        rows = [",".join(header)]
        for i in range(len(data["images"])):
            vals = np.concatenate([data["weights"][i], data["pose"][i]])
            rows.append(f"images/{i:06d}.png," + ",".join(f"{x:.4f}" for x in vals))
        with atomic_path(d / "labels.csv", inputs) as tmp:
            Path(tmp).write_text("\n".join(rows) + "\n")
        written.append(d / "labels.csv")
    return written


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)
