"""The pose convention, the CPU renderer and the synthetic faces (issue 10, item 1)."""

import subprocess
import sys

import numpy as np
import pytest

from perfcap.face.pose import (Camera, crop_view, head_angles, head_from_view, head_in_view, head_matrix,
                               rotation_error_deg, solve_translation, to_camera)


def test_pose_round_trips_and_conventions():
    rng = np.random.default_rng(0)
    a = rng.uniform([-60, -35, -25], [60, 35, 25], (50, 3))
    assert np.allclose(head_angles(head_matrix(a)), a, atol=1e-6)
    assert np.allclose(rotation_error_deg(a, a + [0, 0, 5]), 5, atol=1e-6)
    cam = Camera.default(640, 480)
    eyes = np.array([[-4.5, 3.4, 8.6], [4.5, 3.4, 8.6]])  # the subject's right (36) and left (45) eye corners
    px = cam.project(to_camera(eyes, head_matrix([0, 0, 0]), [0, 0, 60]))
    assert px[1, 0] > px[0, 0] and abs(px[0, 1] - px[1, 1]) < 1e-6  # left eye at larger image x, level
    chin_up = cam.project(to_camera(np.array([[0, -7.6, 10.4]]), head_matrix([0, -20, 0]), [0, 0, 60]))
    chin = cam.project(to_camera(np.array([[0, -7.6, 10.4]]), head_matrix([0, 0, 0]), [0, 0, 60]))
    assert chin_up[0, 1] < chin[0, 1]  # pitch < 0 lifts the chin
    turned = cam.project(to_camera(eyes, head_matrix([30, 0, 0]), [0, 0, 60]))
    assert turned[1, 0] - turned[0, 0] < px[1, 0] - px[0, 0]  # a turned face shows a narrower eye line


def test_crop_view_and_translation():
    cam = Camera.default(640, 480)
    r = head_matrix([15, -10, 5])
    v = crop_view(cam, 500.0, 80.0, 0.4)
    assert np.allclose(head_from_view(head_in_view(r, v), v), r)
    assert np.allclose(crop_view(cam, cam.cx, cam.cy, 0.0), np.eye(3))
    pts = np.random.default_rng(1).normal(0, 5, (40, 3))
    t = np.array([-8.0, 4.0, 75.0])
    assert np.allclose(solve_translation(pts, r, cam.project(to_camera(pts, r, t)), cam), t, atol=1e-6)


@pytest.fixture(scope="module")
def mesh():
    from perfcap.face.render import HeadMesh

    return HeadMesh(n_identity=10)


@pytest.fixture(scope="module")
def renderer(mesh):
    from perfcap.face.render import Renderer

    r = Renderer(160, 160, mesh.triangles)
    yield r
    r.release()


def _draw(mesh, renderer, weights, angles=(0, 0, 0)):
    from perfcap.face.render import Posed, vertex_normals

    cam = Camera(330.0, 79.5, 79.5, 160, 160)
    v = to_camera(mesh.vertices(weights), head_matrix(angles), [0, 0.5, 75]).astype(np.float32)
    alb = mesh.albedo((0.6, 0.45, 0.38), (0.1, 0.08, 0.06), (0.55, 0.3, 0.3), (0.15, 0.1, 0.05))
    rgb, alpha = renderer.draw(Posed(v, vertex_normals(v, mesh.triangles), alb), cam)
    return rgb, alpha, cam.project(v[mesh.landmarks])


def test_render_landmarks_on_the_face_and_controls_show(mesh, renderer):
    w = np.zeros(53, np.float32)
    rgb, alpha, lm = _draw(mesh, renderer, w)
    assert rgb.shape == (160, 160, 3) and 0.2 < alpha.mean() < 0.9
    ij = np.round(lm).astype(int)
    on = alpha[ij[:, 1], ij[:, 0]]
    assert on[17:].all() and on.sum() >= 64  # landmarks land on the head (the jaw line is its outline)
    gray = rgb.astype(float).mean(2)

    def dark_between_lips(img, lm_):  # share of the outer-lip box darker than 0.6 x the face's median
        x0, x1 = int(lm_[48, 0]), int(lm_[54, 0])
        y0, y1 = int(lm_[51, 1]), int(lm_[57, 1]) + 1
        return (img[y0:y1, x0:x1] < 0.6 * np.median(img[alpha])).mean()

    jaw = w.copy()
    jaw[mesh.names.index("jawOpen")] = 1.0
    rgb_j, _, lm_j = _draw(mesh, renderer, jaw)
    assert lm_j[57, 1] - lm_j[51, 1] > (lm[57, 1] - lm[51, 1]) + 3  # the mouth opened by pixels
    assert dark_between_lips(rgb_j.astype(float).mean(2), lm_j) > dark_between_lips(gray, lm) + 0.1

    blink = w.copy()
    blink[mesh.names.index("eyeBlink_L")] = 1.0
    _, _, lm_b = _draw(mesh, renderer, blink)
    lid = lambda p: np.linalg.norm(p[43] - p[47]) + np.linalg.norm(p[44] - p[46])  # noqa: E731 - left eye
    assert lid(lm_b) < 0.4 * lid(lm)
    assert abs((lm_b[37, 1] - lm_b[41, 1]) - (lm[37, 1] - lm[41, 1])) < 0.5  # the right eye stays open


def test_gaze_turns_the_eyeballs(mesh, renderer):
    """ICT's eyeLook shapes move only the lids; the renderer turns the eyeballs (render.gaze_angles): the
    pupils follow eyeLookOut_L + eyeLookIn_R to the subject's left (larger image x) and eyeLookUp up."""
    from perfcap.face.render import gaze_angles

    def pupils(weights):
        rgb, alpha, lm = _draw(mesh, renderer, weights)
        g = rgb.astype(float).mean(2)
        out = []
        for eye in (range(36, 42), range(42, 48)):
            (x0, y0), (x1, y1) = lm[list(eye)].min(0) - 2, lm[list(eye)].max(0) + 2
            ys, xs = np.mgrid[int(y0):int(y1) + 1, int(x0):int(x1) + 1]
            box = g[ys, xs]
            dark = box <= np.percentile(box, 15)  # the iris and pupil are the darkest of the eye's box
            out.append([xs[dark].mean(), ys[dark].mean()])
        return np.array(out)

    w = np.zeros(53, np.float32)
    left = w.copy()
    left[[mesh.names.index("eyeLookOut_L"), mesh.names.index("eyeLookIn_R")]] = 1.0
    up = w.copy()
    up[[mesh.names.index("eyeLookUp_L"), mesh.names.index("eyeLookUp_R")]] = 1.0
    assert np.allclose(gaze_angles(left, mesh.names), [[30, 0], [30, 0]])  # both eyes turn the same way
    p0, pl, pu = pupils(w), pupils(left), pupils(up)
    assert (pl[:, 0] - p0[:, 0] > 1.0).all() and (np.abs(pl[:, 1] - p0[:, 1]) < 1.0).all()
    assert (p0[:, 1] - pu[:, 1] > 0.5).all()


def test_expression_sampler_is_sparse_and_correlated(mesh):
    from perfcap.face.synth import ExpressionSampler

    s = ExpressionSampler(mesh.names)
    rng = np.random.default_rng(0)
    w = np.stack([s(rng) for _ in range(3000)])
    assert w.min() >= 0 and w.max() <= 1
    assert np.median((w > 0.05).sum(1)) < 15  # a face uses a few controls at a time
    n = mesh.names
    r = np.corrcoef(w[:, n.index("mouthSmile_L")], w[:, n.index("mouthSmile_R")])[0, 1]
    assert r > 0.6  # smiles mostly on both sides...
    asym = np.abs(w[:, n.index("mouthSmile_L")] - w[:, n.index("mouthSmile_R")]) > 0.3
    assert 0.01 < asym.mean() < 0.2  # ...and sometimes on one
    assert (w[:, n.index("eyeBlink_L")] > 0.8).mean() > 0.05



def test_smiles_that_show_the_teeth_raise_the_upper_lip_and_leave_other_seeds_alone(mesh):
    """``teeth``: broad smiles part the lips by the upper lip, not the jaw; at 0 a seed draws what it drew
    before the option (the rig cards' validation and test renders stay the same faces)."""
    from perfcap.face.synth import ExpressionSampler

    n = mesh.names
    plain = np.stack([ExpressionSampler(mesh.names)(rng) for rng in [np.random.default_rng(5)] for _ in range(2000)])
    again = np.stack([ExpressionSampler(mesh.names, teeth=0.0)(rng) for rng in [np.random.default_rng(5)] for _ in range(2000)])
    teeth = np.stack([ExpressionSampler(mesh.names, teeth=0.5)(rng) for rng in [np.random.default_rng(5)] for _ in range(2000)])
    assert np.array_equal(plain, again)
    smile, up = n.index("mouthSmile_L"), n.index("mouthUpperUp_L")
    broad = teeth[:, smile] > 0.5
    assert (teeth[broad, up] > 0.2).mean() > 0.3 and (plain[plain[:, smile] > 0.5, up] > 0.2).mean() < 0.1
    shown = broad & (teeth[:, up] > 0.3)
    assert np.median(teeth[shown, n.index("jawOpen")]) < 0.3  # the jaw barely open under the raised lip

def test_render_cli_writes_images_weights_and_a_sheet(tmp_path):
    out = tmp_path / "r"
    r = subprocess.run([sys.executable, "-m", "perfcap", "face", "render", "--n", "6", "--seed", "3", "-o", str(out),
                        "--png", "--quiet"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    z = np.load(out / "renders.npz")
    assert z["images"].shape == (6, 144, 144, 3) and z["weights"].shape == (6, 53) and z["pose"].shape == (6, 6)
    assert (out / "contact_sheet.png").stat().st_size > 1000 and len(list((out / "images").glob("*.png"))) == 6
    rows = (out / "labels.csv").read_text().splitlines()
    assert rows[0].split(",")[1] == "browDown_L" and len(rows) == 7
    assert ((z["landmarks"] >= 0) & (z["landmarks"] < 144)).all()  # the window holds the whole face
    again = subprocess.run([sys.executable, "-m", "perfcap", "face", "render", "--n", "2", "--seed", "3", "-o",
                            str(tmp_path / "r2"), "--quiet"], capture_output=True, text=True)
    assert again.returncode == 0
    assert np.array_equal(np.load(tmp_path / "r2" / "renders.npz")["weights"], z["weights"][:2])  # seeded
    bad = subprocess.run([sys.executable, "-m", "perfcap", "face", "render", "--n", "0", "-o", str(tmp_path / "x")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
