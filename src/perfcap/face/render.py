"""Software rendering of the ICT head on the CPU (OpenGL 4.5 through Mesa's llvmpipe, moderngl, EGL; no
display, no GPU).

:class:`HeadMesh` holds the parts a camera sees (skin, mouth socket, gums, teeth, eyeballs with
irises; ICT-FaceKit's vertex ranges) with the identity and expression deltas restricted to them and a
per-vertex albedo map (skin, darker brows, redder lips). :class:`Renderer` draws a posed mesh through a
pinhole :class:`~perfcap.face.pose.Camera` into an ``[H, W, 3]`` image with an alpha mask, lit by a key, a
fill and an ambient light (Lambert plus Blinn-Phong highlights). Scene sampling lives in
:mod:`perfcap.face.synth`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from perfcap.anim.rotations import euler_to_mat
from perfcap.config import shared_path
from perfcap.errors import PerfcapError
from perfcap.face.ict import RANGES
from perfcap.face.pose import Camera

# ICT-FaceKit vertex ranges (README-upstream.md), [start, stop)
PARTS = {
    "face": RANGES["face"], "head": (9409, 11248), "mouth_socket": RANGES["mouth_socket"],
    "eye_socket": (13294, 14062), "gums": RANGES["gums"], "teeth": RANGES["teeth"], "eyeball_L": (22221, 23021),
    "eyeball_R": (23791, 24591),
}
# ICT's "sclera" meshes are the clear cornea shells around the eyeballs (the "iris" meshes), left out; the
# eyelash strips drawn opaque look like thick eyeliner, left out too
# linear-light albedo of the parts that are not skin
PART_ALBEDO = {"mouth_socket": (0.12, 0.04, 0.05), "eye_socket": (0.35, 0.18, 0.16), "gums": (0.22, 0.06, 0.07),
               "teeth": (0.75, 0.72, 0.62), "eyeball_L": (0.78, 0.74, 0.70), "eyeball_R": (0.78, 0.74, 0.70)}
IRIS_DEG, PUPIL_DEG = 32.0, 13.0  # half-angles of the iris and pupil discs seen from the eyeball centre
# gaze at a weight of 1 (deg): ICT's eyeLook shapes move only the lids; the eyeballs are turned here
GAZE_DEG = {"In": 30.0, "Out": 30.0, "Up": 25.0, "Down": 30.0}
SKIN_PARTS = ("face", "head")


def gaze_angles(weights: np.ndarray, names: list[str]) -> np.ndarray:
    """``[2, 2]`` (yaw, pitch) degrees of the left and right eyeballs for ICT weights ``[53]``: yaw > 0 turns
    the gaze towards the subject's left (+X), pitch > 0 up (+Y). ``eyeLookOut_L`` looks to the subject's
    left, ``eyeLookOut_R`` to the right (ARKit's convention)."""
    w = dict(zip(names, np.asarray(weights, float)))
    out = np.zeros((2, 2))
    for k, (side, sign) in enumerate((("L", 1.0), ("R", -1.0))):
        g = {d: w.get(f"eyeLook{d}_{side}", 0.0) * a for d, a in GAZE_DEG.items()}
        out[k] = sign * (g["Out"] - g["In"]), g["Up"] - g["Down"]
    return out


@dataclass
class Posed:
    """One posed head in the camera frame: ``vertices [V, 3]`` cm, ``normals [V, 3]``, ``albedo [V, 3]``."""

    vertices: np.ndarray
    normals: np.ndarray
    albedo: np.ndarray


class HeadMesh:
    """The visible ICT parts, compacted: ``neutral [V, 3]`` cm, ``triangles [T, 3]``, ``expr [53, V, 3]``,
    ``identity [K, V, 3]`` cm per unit coefficient, ``landmarks [68]`` (iBUG-68 order, indices into V),
    ``part [V]`` (index into :data:`PARTS`), ``skin [V]`` bool, ``brow [V]``, ``lip [V]`` masks 0..1."""

    def __init__(self, n_identity: int = 40) -> None:
        z = np.load(shared_path("data", "face", "ict-facekit", "ict_facekit.npz"))
        keep = np.zeros(len(z["neutral"]), bool)
        part = np.full(len(z["neutral"]), -1)
        for k, (a, b) in enumerate(PARTS.values()):
            keep[a:b] = True
            part[a:b] = k
        tri = z["triangles"]
        tri = tri[keep[tri].all(1)]
        used = np.flatnonzero(keep)
        remap = np.full(len(keep), -1)
        remap[used] = np.arange(len(used))
        self.triangles = remap[tri].astype(np.int32)
        self.neutral = z["neutral"][used].astype(np.float32)
        self.names = [str(n) for n in z["expression_names"]]
        self.expr = z["expression_deltas"][:, used].astype(np.float32)
        self.identity = z["identity_deltas"][:n_identity, used].astype(np.float32)
        self.part = part[used]
        names = list(PARTS)
        self.skin = np.isin(self.part, [names.index(p) for p in SKIN_PARTS])
        lm = json.loads(shared_path("data", "face", "ict-facekit", "vertex_indices.json").read_text())
        self.landmarks = remap[np.array(lm["idx_to_landmark_verts"])]
        if (self.landmarks < 0).any():
            raise PerfcapError("ICT landmark vertices fall outside the rendered parts")
        self.brow, self.lip = self._feature_masks()
        self.iris, self.pupil = self._eye_masks()
        self._flat_expr = self.expr.reshape(len(self.expr), -1)
        self.eyeballs = {side: np.flatnonzero(self.part == list(PARTS).index(f"eyeball_{side}")) for side in "LR"}
        self._flat_id = self.identity.reshape(len(self.identity), len(self.neutral) * 3)
        self._base = np.zeros((len(self.neutral), 3), np.float32)  # the fixed colours of the non-skin parts
        for p, c in PART_ALBEDO.items():
            self._base[self.part == list(PARTS).index(p)] = c

    def _feature_masks(self) -> tuple[np.ndarray, np.ndarray]:
        """Soft masks where brows (a band along landmarks 17-21, 22-26) and lips (inside the outer lip
        contour 48-59, seen head-on) are, on the neutral face."""
        v = self.neutral
        p = v[self.landmarks]
        brow = np.zeros(len(v), np.float32)
        for seg in (range(17, 21), range(22, 26)):
            for i in seg:
                a, b = p[i], p[i + 1]
                d = b - a
                s = np.clip(((v - a) @ d) / (d @ d), 0, 1)
                dist = np.linalg.norm(v - (a + s[:, None] * d), axis=1)
                brow = np.maximum(brow, np.clip(1.0 - (dist - 0.35) / 0.3, 0, 1))
        import cv2

        poly = p[48:60, :2].astype(np.float32)
        front = v[:, 2] > p[48:60, 2].min() - 1.5
        lip = np.array([cv2.pointPolygonTest(poly, (float(x), float(y)), True) for x, y in v[:, :2]], np.float32)
        lip = np.clip(lip / 0.15 + 1, 0, 1) * front
        return brow * self.skin, lip * self.skin

    def _eye_masks(self) -> tuple[np.ndarray, np.ndarray]:
        """Vertices of each eyeball inside the iris and pupil discs (angle from the eye's +Z axis)."""
        iris = np.zeros(len(self.neutral), bool)
        pupil = np.zeros(len(self.neutral), bool)
        names = list(PARTS)
        for p in ("eyeball_L", "eyeball_R"):
            s = self.part == names.index(p)
            v = self.neutral[s]
            c = (v.min(0) + v.max(0)) / 2
            d = (v - c) / np.linalg.norm(v - c, axis=1, keepdims=True)
            ang = np.rad2deg(np.arccos(np.clip(d[:, 2], -1, 1)))
            # the back of the eyeball shows through the iris mesh's pupil hole: dark too
            iris[s], pupil[s] = ang < IRIS_DEG, (ang < PUPIL_DEG) | (ang > 120)
        return iris, pupil

    def vertices(self, expression: np.ndarray, identity: np.ndarray | None = None) -> np.ndarray:
        """Head-frame vertices ``[V, 3]`` cm for weights ``[53]`` and identity coefficients ``[K]``."""
        v = self.neutral.reshape(-1) + np.asarray(expression, np.float32) @ self._flat_expr
        if identity is not None:
            v = v + np.asarray(identity, np.float32) @ self._flat_id[: len(identity)]
        v = v.reshape(-1, 3)
        for side, (yaw, pitch) in zip("LR", gaze_angles(expression, self.names)):
            if yaw or pitch:
                idx = self.eyeballs[side]
                e = v[idx]
                c = (e.min(0) + e.max(0)) / 2
                r = euler_to_mat(np.deg2rad(np.array([yaw, -pitch, 0.0])), "YXZ").astype(np.float32)
                v[idx] = (e - c) @ r.T + c
        return v

    def albedo(self, skin_rgb: np.ndarray, brow_rgb: np.ndarray, lip_rgb: np.ndarray,
               iris_rgb: np.ndarray, mottle: np.ndarray | None = None, hair_rgb: np.ndarray | None = None,
               hairline_cm: float = 8.0) -> np.ndarray:
        """Per-vertex linear albedo ``[V, 3]``: skin with brows and lips blended in, fixed part colours,
        the given iris colour; ``mottle [V]`` multiplies the skin (low-frequency variation); ``hair_rgb``
        paints the scalp above ``hairline_cm`` (neutral height; the brows are near 5 cm) and the back of
        the head (short hair: the head's outline and its frame around the face, not its volume)."""
        a = self._base.copy()
        a[self.iris] = iris_rgb
        a[self.pupil] = (0.02, 0.02, 0.02)
        s = self.skin
        skin = np.broadcast_to(np.asarray(skin_rgb, np.float32), (int(s.sum()), 3))
        if mottle is not None:
            skin = skin * mottle[s, None]
        lip, brow = self.lip[s, None], self.brow[s, None]
        skin = skin * (1 - lip) + np.asarray(lip_rgb, np.float32) * lip
        skin = skin * (1 - brow) + np.asarray(brow_rgb, np.float32) * brow
        if hair_rgb is not None:
            y, z = self.neutral[s, 1], self.neutral[s, 2]
            hair = ((y > hairline_cm) | ((z < 2.0) & (y > -1.0)))[:, None]
            skin = np.where(hair, np.asarray(hair_rgb, np.float32), skin)
        a[s] = skin
        return a


def vertex_normals(v: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``[V, 3]`` of triangles ``[T, 3]`` over vertices ``[V, 3]``."""
    fn = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    n = np.zeros_like(v)
    idx = tri.reshape(-1)
    w = np.repeat(fn, 3, axis=0)
    for c in range(3):  # bincount is an order faster than np.add.at
        n[:, c] = np.bincount(idx, weights=w[:, c], minlength=len(v))
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


_VS = """
#version 330
uniform vec4 intr;  // f, cx, cy (pixels, centres at integers), unused
uniform vec2 size;  // W, H pixels
uniform vec2 clip;  // near, far cm
in vec3 in_pos; in vec3 in_nrm; in vec3 in_alb;
out vec3 v_pos; out vec3 v_nrm; out vec3 v_alb;
void main() {
    float z = in_pos.z;
    float u = intr.x * in_pos.x + (intr.y + 0.5) * z;  // (pixel edge coordinate) * z
    float v = intr.x * in_pos.y + (intr.z + 0.5) * z;
    float n = clip.x, f = clip.y;
    gl_Position = vec4(2.0 * u / size.x - z, z - 2.0 * v / size.y, z * (f + n) / (f - n) - 2.0 * f * n / (f - n), z);
    v_pos = in_pos; v_nrm = in_nrm; v_alb = in_alb;
}
"""

_FS = """
#version 330
uniform vec3 key_dir; uniform vec3 fill_dir;  // towards the lights, camera frame
uniform vec3 light;  // key, fill, ambient intensities
uniform vec2 spec;   // strength, exponent
in vec3 v_pos; in vec3 v_nrm; in vec3 v_alb;
out vec4 color;
void main() {
    vec3 n = normalize(v_nrm);
    vec3 view = normalize(-v_pos);
    if (dot(n, view) < 0.0) n = -n;
    float d = light.x * max(dot(n, key_dir), 0.0) + light.y * max(dot(n, fill_dir), 0.0) + light.z;
    vec3 h = normalize(key_dir + view);
    float s = spec.x * light.x * pow(max(dot(n, h), 0.0), spec.y);
    vec3 c = v_alb * d + vec3(s);
    color = vec4(pow(clamp(c, 0.0, 1.0), vec3(1.0 / 2.2)), 1.0);
}
"""


@dataclass
class Lighting:
    """Directions towards the lights (camera frame, unit), intensities, highlight strength/exponent."""

    key_dir: tuple[float, float, float] = (0.3, -0.4, -0.85)
    fill_dir: tuple[float, float, float] = (-0.5, 0.0, -0.85)
    key: float = 0.8
    fill: float = 0.25
    ambient: float = 0.25
    spec: float = 0.08
    shininess: float = 24.0


class Renderer:
    """An offscreen OpenGL context and framebuffer of ``width x height``; :meth:`draw` renders one posed
    head. Contexts are per process (create one after forking)."""

    def __init__(self, width: int, height: int, triangles: np.ndarray) -> None:
        try:
            import moderngl

            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as e:  # noqa: BLE001 - any failure to get a GL context is the same user problem
            raise PerfcapError(f"cannot create an OpenGL context for rendering (Mesa EGL; {e}); "
                               "run scripts/setup.sh, which installs libegl1 and libgl1-mesa-dri") from None
        self.w, self.h = int(width), int(height)
        self.fbo = self.ctx.framebuffer(self.ctx.renderbuffer((self.w, self.h), 4),
                                        self.ctx.depth_renderbuffer((self.w, self.h)))
        self.prog = self.ctx.program(vertex_shader=_VS, fragment_shader=_FS)
        self.n_vert = int(triangles.max()) + 1
        self.vbo = self.ctx.buffer(reserve=self.n_vert * 9 * 4)
        self.ibo = self.ctx.buffer(np.ascontiguousarray(triangles, np.int32).tobytes())
        self.vao = self.ctx.vertex_array(self.prog, [(self.vbo, "3f 3f 3f", "in_pos", "in_nrm", "in_alb")],
                                         index_buffer=self.ibo, index_element_size=4)

    def draw(self, posed: Posed, camera: Camera, lighting: Lighting = Lighting()) -> tuple[np.ndarray, np.ndarray]:
        """Render; returns ``(rgb [H, W, 3] uint8, alpha [H, W] bool)``, row 0 at the top."""
        import moderngl

        data = np.concatenate([posed.vertices, posed.normals, posed.albedo], axis=1).astype(np.float32)
        self.vbo.write(np.ascontiguousarray(data).tobytes())
        p = self.prog
        p["intr"].value = (camera.f_px, camera.cx, camera.cy, 0.0)
        p["size"].value = (float(self.w), float(self.h))
        z = posed.vertices[:, 2]
        p["clip"].value = (max(float(z.min()) * 0.5, 0.5), float(z.max()) * 2 + 10)
        p["key_dir"].value = tuple(_unit(lighting.key_dir))
        p["fill_dir"].value = tuple(_unit(lighting.fill_dir))
        p["light"].value = (lighting.key, lighting.fill, lighting.ambient)
        p["spec"].value = (lighting.spec, lighting.shininess)
        self.fbo.use()
        self.ctx.viewport = (0, 0, self.w, self.h)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.ctx.enable(moderngl.DEPTH_TEST)
        self.ctx.disable(moderngl.CULL_FACE)
        self.vao.render(moderngl.TRIANGLES)
        buf = np.frombuffer(self.fbo.read(components=4), np.uint8).reshape(self.h, self.w, 4)[::-1]
        return np.ascontiguousarray(buf[..., :3]), buf[..., 3] > 0

    def release(self) -> None:
        self.ctx.release()


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)
