"""Image to rig controls (issue 10): the shipped rig network and the fitting path on real video, photos and
held-out renders, the CLI's outputs and its errors."""

import json
import subprocess
import sys

import cv2
import numpy as np
import torch
import pytest

from perfcap.anim.curves import read
from perfcap.config import REPO_ROOT, shared_path
from perfcap.face.evaluate_rig import events, match_events, pearson
from perfcap.face.rig import DEFAULT_RIG, hold_lost

STRETCH = (4320, 4560)  # 10 s of franck talking and smiling, from the test split (frames no training saw)


def cli(*args):
    return subprocess.run([sys.executable, "-m", "perfcap", "face", *map(str, args)], capture_output=True, text=True)


def lip_gap(labels, frames):
    """Inner-lip opening (62-66) over the eye-corner distance, from franck's shipped labels."""
    p = labels.points[frames]
    return np.linalg.norm(p[:, 66] - p[:, 62], axis=1) / np.linalg.norm(p[:, 45] - p[:, 36], axis=1)


@pytest.fixture(scope="module")
def rig_json(tmp_path_factory, franck):
    out = tmp_path_factory.mktemp("rig") / "rig.json"
    r = cli("rig", franck, "-o", out, "--start", STRETCH[0], "--max-frames", STRETCH[1] - STRETCH[0], "--quiet",
            "--threads", 1)
    assert r.returncode == 0, r.stderr
    return read(out), r.stdout


def test_rig_cnn_on_real_video_follows_the_mouth_and_the_reference(rig_json, labels):
    c, stdout = rig_json
    assert "rigged 240 frames" in stdout
    assert "jawOpen" in c.names and "mouthSmileLeft" in c.names and "browInnerUp" in c.names
    assert c.names[-7:] == ["headYaw", "headPitch", "headRoll", "headX", "headY", "headZ", "found"]
    assert len(c.names) == 51 + 7 and c.fps == 24.0 and len(c.values) == 240
    assert c["found"].mean() > 0.95
    w = c.values[:, :51]
    assert w.min() >= 0 and w.max() <= 1
    frames = np.arange(*STRETCH)
    assert pearson(c["jawOpen"], lip_gap(labels, frames)) > 0.6
    from perfcap.face.reference import shipped

    ref = shipped("franck_mediapipe")
    ref_jaw = ref.scores[frames, ref.names.index("jawOpen")].astype(float)
    assert pearson(c["jawOpen"], ref_jaw) > 0.6
    # the head of a webcam talker: turned a little, at arm's length
    assert np.abs(c["headYaw"]).max() < 45 and 20 < np.median(c["headZ"]) < 150


def test_rig_fit_path_and_formats(tmp_path, franck, labels):
    out = tmp_path / "fit.csv"
    r = cli("rig", franck, "-o", out, "--method", "fit", "--names", "ict", "--start", STRETCH[0], "--max-frames",
            120, "--quiet", "--threads", 1)
    assert r.returncode == 0, r.stderr
    c = read(out)
    assert "mouthSmile_L" in c.names and "cheekPuff_R" in c.names and len(c.values) == 120
    assert pearson(c["jawOpen"], lip_gap(labels, np.arange(STRETCH[0], STRETCH[0] + 120))) > 0.6
    # landmarks from the per-actor tracker, fitted
    lab = tmp_path / "lm.csv"
    assert cli("track", franck, "-o", lab, "--start", STRETCH[0], "--max-frames", 120, "--quiet").returncode == 0
    out2 = tmp_path / "fit2.json"
    r = cli("rig", franck, "-o", out2, "--method", "fit", "--landmarks", lab, "--start", STRETCH[0],
            "--max-frames", 120, "--quiet")
    assert r.returncode == 0, r.stderr
    assert pearson(read(out2)["jawOpen"], lip_gap(labels, np.arange(STRETCH[0], STRETCH[0] + 120))) > 0.7


def test_rig_preview_shows_video_beside_the_head(tmp_path, franck):
    from perfcap.face.video import read_frames, video_info

    out, prev = tmp_path / "r.json", tmp_path / "side.mp4"
    r = cli("rig", franck, "-o", out, "--max-frames", 12, "--preview", prev, "--quiet")
    assert r.returncode == 0, r.stderr
    info = video_info(prev)
    assert (info.width, info.height, info.n_frames) == (360 + 288, 288, 12)
    _, im = read_frames(prev, [6])
    head = im[0][:, 360:].astype(float)
    assert head[100:200, 100:200].mean() > 60  # the head is drawn in the right half...
    assert head[:, :20].mean() < 20  # ...on black


def test_rig_marks_lost_frames_and_refuses_bad_input(tmp_path, noise_video):
    out = tmp_path / "n.json"
    r = cli("rig", noise_video, "-o", out, "--quiet")
    assert r.returncode == 2 and "no face found" in r.stderr and "Traceback" not in r.stderr
    c = read(out)
    assert (c["found"] == 0).all() and np.isfinite(c.values).all()
    r = cli("rig", tmp_path / "missing.mp4", "-o", out)
    assert r.returncode == 2 and "missing.mp4" in r.stderr and "Traceback" not in r.stderr
    r = cli("rig", noise_video, "-o", tmp_path / "x.bvh")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    r = cli("rig", noise_video, "-o", out, "--landmarks", out)
    assert r.returncode == 2 and "--method fit" in r.stderr


def test_rig_on_held_out_renders(tmp_path):
    from perfcap.face.evaluate_rig import evaluate_renders

    d = tmp_path / "held_out"
    assert cli("render", "--n", 24, "--seed", 9999, "-o", d, "--quiet").returncode == 0
    rep = evaluate_renders(DEFAULT_RIG, d)
    assert rep["found"] >= 22
    assert rep["weights_mae"] < 0.08 and rep["rotation_deg_median"] < 6
    assert rep["oracle_crop"]["weights_mae"] < 0.08 and rep["oracle_crop"]["weights_mae_with_parts"] < 0.08


def test_smile_tells_the_photo_pairs_apart():
    from perfcap.face.rig import RigTracker, rig_image

    tr = RigTracker(DEFAULT_RIG)
    i_s = tr.names.index("mouthSmile_L"), tr.names.index("mouthSmile_R")
    ordered = []
    for k in range(1, 9):
        s = []
        for kind in ("03_neutral", "08_smiling"):
            p = shared_path("data", "face", "more", "images", f"frl_{k:03d}_{kind}.jpg")
            w, _, ok = rig_image(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB), tr)
            assert ok
            s.append(w[list(i_s)].mean())
        ordered.append(s[1] > s[0])
    assert sum(ordered) >= 7


def test_hold_lost_and_blink_events():
    v = np.array([[1.0], [2.0], [np.nan], [np.nan], [5.0]])
    f = np.array([False, True, False, False, True])
    assert hold_lost(v, f)[:, 0].tolist() == [0.0, 2.0, 2.0, 2.0, 5.0]
    a = np.array([0, 0.9, 0.9, 0, 0, 0, 0, 0.8, 0, 0, 0, 0, 0.0])
    b = np.array([0, 0, 0.9, 0.9, 0, 0, 0, 0, 0, 0, 0.7, 0.7, 0.0])
    assert events(a) == [(1, 3), (7, 8)]
    m = match_events(events(a), events(b))
    assert m["precision"] == 0.5 and m["recall"] == 0.5 and m["n_ref"] == 2


def test_shipped_rig_model_loads_and_is_small(tmp_path):
    from perfcap.face.rig_train import load_rig

    assert DEFAULT_RIG.stat().st_size < 50e6
    model, pkg = load_rig(DEFAULT_RIG)
    assert pkg["format"] == "perfcap-face-rig" and len(pkg["meta"]["names"]) == 53
    assert len(pkg["eyes"]["meta"]["dead_zone"]) == 14  # the eyes read by their own network
    assert (REPO_ROOT / "models" / "face" / "rig.card.md").exists()
    # the network owns its weights: training it leaves the loaded file's tensors as they were (a float32
    # file, whose tensors the network could take as they are)
    torch.save({**pkg, "model": {k: v.float() for k, v in pkg["model"].items()}}, tmp_path / "rig32.pt")
    model, pkg = load_rig(tmp_path / "rig32.pt")
    p = next(model.parameters())
    before = pkg["model"]["stem.0.weight"].clone()
    with torch.no_grad():
        p.add_(1.0)
    assert p.dtype == torch.float32 and torch.equal(pkg["model"]["stem.0.weight"], before)


def test_train_rig_trains_resumes_and_exports(tmp_path):
    from perfcap.face.rig_train import load_rig

    tr, va, run, out = tmp_path / "tr", tmp_path / "va", tmp_path / "run", tmp_path / "rig.pt"
    assert cli("render", "--n", 12, "--seed", 1, "-o", tr, "--quiet").returncode == 0
    assert cli("render", "--n", 6, "--seed", 2, "-o", va, "--quiet").returncode == 0
    args = ["train-rig", tr, "--val", va, "-o", run, "--batch", 8, "--eval-every", 2, "--threads", 1, "--quiet"]
    r = cli(*args, "--steps", 2)
    assert r.returncode == 0, r.stderr
    r = cli(*args, "--steps", 4, "--export", out)
    assert r.returncode == 0 and "resumed from" in r.stderr and "at step 2" in r.stderr, r.stderr
    model, pkg = load_rig(out)
    hist = json.loads((run / "summary.json").read_text())["history"]
    best = min(hist, key=lambda h: h["weights_mae"] + h["rotation_deg"] / 30)["step"]  # validation's choice
    assert [h["step"] for h in hist] == [2, 4] and pkg["step"] == best and len(pkg["meta"]["dead_zone"]) == 53
    import torch

    stored = torch.load(out, weights_only=True)["model"].values()
    assert all(v.dtype == torch.float16 for v in stored if v.is_floating_point())  # shipped in half precision


def test_train_rig_fine_tunes_the_shipped_model_and_keeps_its_part_networks(tmp_path):
    """``--init``: the face network starts from the shipped weights (a step at a negligible rate leaves them
    as they were, to fp16 rounding; batch norm's running statistics move with the batch, not the rate), and
    the shipped eye and mouth networks join the export unchanged."""
    tr, run, out = tmp_path / "tr", tmp_path / "run", tmp_path / "rig.pt"
    assert cli("render", "--n", 8, "--seed", 1, "-o", tr, "--quiet").returncode == 0
    r = cli("train-rig", tr, "--val", tr, "-o", run, "--init", DEFAULT_RIG, "--steps", 1, "--batch", 8,
            "--lr", 1e-12, "--threads", 1, "--quiet", "--export", out)
    assert r.returncode == 0, r.stderr
    new, old = torch.load(out, weights_only=True), torch.load(DEFAULT_RIG, weights_only=True)
    assert new["meta"]["init"] == DEFAULT_RIG.name and new["model_config"] == old["model_config"]
    assert max(float((new["model"][k].float() - v.float()).abs().max()) for k, v in old["model"].items()
               if v.is_floating_point() and "running_" not in k) < 2e-3
    for key in ("eyes", "mouth"):
        assert new[key]["meta"] == old[key]["meta"]
        assert all(torch.equal(new[key]["model"][k], v) for k, v in old[key]["model"].items())
    bad = cli("train-rig", tr, "--val", tr, "-o", tmp_path / "run2", "--init", tmp_path / "none.pt", "--quiet")
    assert bad.returncode != 0 and "none.pt" in bad.stderr and "Traceback" not in bad.stderr


def test_a_face_lost_for_a_stretch_is_marked_and_found_again(tmp_path, franck):
    from perfcap.face.video import read_frames

    from .conftest import write_video

    _, faces = read_frames(franck, list(range(4320, 4332)))
    rng = np.random.default_rng(1)
    gap = [np.full_like(faces[0], int(rng.integers(0, 255))) for _ in range(6)]  # the camera covered
    video = write_video(tmp_path / "gap.mp4", list(faces[:6]) + gap + list(faces[6:]))
    out = tmp_path / "gap.csv"
    r = cli("rig", video, "-o", out, "--quiet")
    assert r.returncode == 0, r.stderr
    found = read(out)["found"]
    assert found[:6].all() and not found[6:12].any() and found[13:].all()  # re-acquired within a frame


def test_renders_of_two_sizes_train_together(tmp_path):
    """A folder rendered at twice the size is brought to the first folder's: the same faces (same seed) then
    have the same landmarks and camera, and nearly the same pixels."""
    from perfcap.face.rig_train import load_renders

    for size in (144, 288):
        assert cli("render", "--n", 2, "--seed", 3, "--size", size, "-o", tmp_path / str(size), "--quiet").returncode == 0
    small, both = load_renders([tmp_path / "144"]), load_renders([tmp_path / "144", tmp_path / "288"])
    assert both.images.shape == (4, 144, 144, 3)
    assert np.allclose(both.landmarks[2:], small.landmarks, atol=1e-3)
    assert np.allclose(both.camera[2:], small.camera, atol=1e-3)
    assert np.abs(both.images[2:].astype(float) - small.images).mean() < 4.0


def test_a_mirrored_render_gives_the_mirrored_training_sample():
    """The flip augmentation (``rig_train.mirror_crop``, ``mirror_controls``, ``MIRROR_6D``) against the
    geometry: the render mirrored as a whole picture (image, landmarks, camera, pose ``S R S``, sides of the
    controls) crops to exactly the mirrored crop, points, weights and rotation."""
    from perfcap.face import rig_train as rt
    from perfcap.face.labels import IBUG68_FLIP
    from perfcap.face.pose import head_angles, head_matrix
    from perfcap.face.synth import generate

    g = generate(3, seed=7, real_backgrounds=False)
    r = rt.Renders(g["images"], g["landmarks"], g["weights"], g["pose"], g["camera"], [str(n) for n in g["names"]])
    w = r.images.shape[2]
    cmap = rt.mirror_controls(r.names)
    assert r.names[cmap[r.names.index("eyeBlink_L")]] == "eyeBlink_R" and sorted(cmap) == list(range(53))
    s = np.diag([-1.0, 1.0, 1.0])
    pts = np.stack([w - 1 - r.landmarks[..., 0], r.landmarks[..., 1]], -1)[:, list(IBUG68_FLIP)]
    cam = r.camera.copy()
    cam[:, 1] = w - 1 - cam[:, 1]
    pose = r.pose.copy()
    pose[:, :3] = head_angles(s @ head_matrix(r.pose[:, :3]) @ s)
    m = rt.Renders(np.ascontiguousarray(r.images[:, :, ::-1]), pts, r.weights[:, cmap], pose, cam, r.names)
    rng = np.random.default_rng(0)
    for i in range(len(r)):
        xa, pa, wa, ra = rt.rig_sample(r, i, 96, None, rng)
        xb, pb, wb, rb = rt.rig_sample(m, i, 96, None, rng)
        xm, pm = rt.mirror_crop(xa, pa)
        assert np.abs(xm - xb).mean() < 1e-3 and np.abs(pm - pb).max() < 1e-4
        assert np.abs(ra * rt.MIRROR_6D - rb).max() < 1e-4 and np.array_equal(wa[cmap], wb)
        assert np.abs(ra * rt.MIRROR_6D - ra).max() > 1e-3 or abs(r.pose[i, 0]) < 1  # a turned head changes


@pytest.mark.parametrize("key", ["eyes", "mouth"])
def test_part_network_trains_exports_into_the_rig_and_reads_mirrored_faces_alike(tmp_path, key):
    """``perfcap face train-eyes`` / ``train-mouth`` on renders at 288 px, resumed, attached to the shipped
    rig (its floors measured on the validation renders); the tracker then reads the part's controls with it,
    and a fine-tune starts from the exported file. A face and its mirror image give the same eye crops,
    sides swapped (the right eye is mirrored into a left one), and mirrored mouth crops."""
    import torch

    from perfcap.face import parts as P
    from perfcap.face.labels import IBUG68_FLIP
    from perfcap.face.rig import RigTracker, rig_image
    from perfcap.face.rig_train import load_renders

    part = P.PARTS[key]
    tr, va, run, out = tmp_path / "tr", tmp_path / "va", tmp_path / "run", tmp_path / f"rig_{key}.pt"
    assert cli("render", "--n", 8, "--seed", 3, "--size", 288, "-o", tr, "--quiet").returncode == 0
    assert cli("render", "--n", 4, "--seed", 4, "--size", 288, "-o", va, "--quiet").returncode == 0
    args = [f"train-{key}", tr, "--val", va, "-o", run, "--batch", 8, "--eval-every", 2, "--threads", 1, "--quiet"]
    r = cli(*args, "--steps", 2)
    assert r.returncode == 0, r.stderr
    r = cli(*args, "--steps", 4, "--export", out)
    assert r.returncode == 0 and "resumed from" in r.stderr, r.stderr
    pkg = torch.load(out, weights_only=True)
    assert pkg["format"] == "perfcap-face-rig" and pkg[key]["meta"]["controls"] == part.names
    assert len(pkg[key]["meta"]["dead_zone"]) == {"eyes": 14, "mouth": 27}[key] and pkg[key]["step"] in (2, 4)
    assert all(v.dtype == torch.float16 for v in pkg[key]["model"].values() if v.is_floating_point())
    assert out.stat().st_size < 50e6

    v = load_renders([va])
    img = v.images[0]
    t = RigTracker(out)
    assert key in t.readers
    bare = {k: v for k, v in pkg.items() if k != key}
    torch.save(bare, tmp_path / "bare.pt")
    assert key not in RigTracker(tmp_path / "bare.pt").readers  # a rig file without it reads it from the face
    # fine-tuning starts from a rig file's part network (one step at a negligible rate: the file's weights)
    r = cli(*args[:5], tmp_path / "tuned", "--init", out, "--steps", 1, "--lr", 1e-12, "--batch", 8,
            "--threads", 1, "--quiet", "--export", tmp_path / "tuned.pt", "--rig", out, "--share", 0.5)
    assert r.returncode == 0, r.stderr
    start, tuned = pkg[key], torch.load(tmp_path / "tuned.pt", weights_only=True)[key]
    assert tuned["meta"]["init"] == out.name and tuned["meta"]["share"] == 0.5 and start["meta"]["share"] == 1.0
    # with a share of 0.5 the part's controls are the mean of the face network's reading and the part's
    half, face = RigTracker(tmp_path / "tuned.pt"), RigTracker(tmp_path / "tuned.pt", **{key: False})
    wh, wf = rig_image(img, half)[0], rig_image(img, face)[0]
    rd = half.readers[key]
    assert np.allclose(wh[rd.index], (wf[rd.index] + rd.read(img, half.find_still(img)[0])) / 2, atol=1e-5)
    assert max(float((tuned["model"][k].float() - w.float()).abs().max()) for k, w in start["model"].items()
               if w.is_floating_point() and "running_" not in k) < 2e-3
    r = cli(*args[:5], tmp_path / "bad", "--export", tmp_path / "bad.pt", "--share", 1.5, "--quiet")
    assert r.returncode != 0 and "share" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "bad").exists()  # refused before any training
    r = cli(*args[:5], tmp_path / "none", "--init", tmp_path / "bare.pt", "--steps", 1, "--quiet")
    assert r.returncode != 0 and f"no {key} network" in r.stderr and "Traceback" not in r.stderr
    w, _, ok = rig_image(img, t)
    reader = t.readers[key]
    assert ok and np.allclose(w[reader.index], reader.read(img, t.find_still(img)[0]), atol=1e-6)

    pts = v.landmarks[0]
    flipped = np.ascontiguousarray(img[:, ::-1])
    mirrored = np.stack([img.shape[1] - 1 - pts[:, 0], pts[:, 1]], 1)[list(IBUG68_FLIP)]
    if key == "eyes":
        for a, b in (("L", "R"), ("R", "L")):
            x = P.part_input(part, img, P.eye_crop(pts, a), a, 48)
            xm = P.part_input(part, flipped, P.eye_crop(mirrored, b), b, 48)
            assert np.abs(x - xm).mean() < 0.02
        c = P.eye_crop(pts, "L")
        assert np.allclose([c.cx, c.cy], (pts[42] + pts[45]) / 2) and c.size == pytest.approx(
            P.EYE_MARGIN * np.linalg.norm(pts[45] - pts[42]))
    else:
        x = P.part_input(part, img, P.mouth_crop(pts), "", 64)
        xm = P.part_input(part, flipped, P.mouth_crop(mirrored), "", 64)
        assert np.abs(x - xm[:, ::-1]).mean() < 0.02
        c = P.mouth_crop(pts)  # below the nose, the lips inside it
        assert c.cy > pts[33, 1] and c.size == pytest.approx(P.MOUTH_SIDE * np.linalg.norm(pts[45] - pts[36]))
        assert (np.abs(pts[48:68] - [c.cx, c.cy]) < c.size / 2).all()
        # a crop and its mirror image read alike, sides swapped: the reading is the mean of the two readings
        x = reader.inputs(img, pts)[None]
        assert np.allclose(reader.read_inputs(x)[0][part.flip_map], reader.read_inputs(x[..., ::-1])[0], atol=1e-6)
        assert np.abs(reader.read(img, pts)[part.flip_map] - reader.read(flipped, mirrored)).max() < 0.02


def test_the_eyes_read_many_frames_at_once_as_each_frame_alone(franck):
    """``rig_video`` reads the eye network :data:`PART_BATCH` frames at a time (compiled, fused, in bf16
    where the CPU has AMX); each frame gets what it reads alone in float32, to 1e-4 in float32 and 0.03 in
    bf16."""
    import torch

    from perfcap.face.parts import EYES, PartReader
    from perfcap.face.rig import DEFAULT_RIG, PART_BATCH, RigTracker
    from perfcap.face.video import iter_frames

    t = RigTracker(eyes=False)
    frames = list(iter_frames(franck, 4400, 4400 + PART_BATCH + 3))
    rgbs = dict(frames)
    tracked = [(rgbs[i], p) for i, p, _, _ in t.track_frames(iter(frames)) if p is not None]
    assert len(tracked) == len(frames)
    alone = PartReader(EYES, t.pkg["eyes"], t.names, DEFAULT_RIG, 1, bf16=False)
    want = np.stack([alone.read(rgb, p) for rgb, p in tracked])
    for bf16, tol in ((False, 1e-4), (True, 0.03)):
        r = PartReader(EYES, t.pkg["eyes"], t.names, DEFAULT_RIG, PART_BATCH, bf16=bf16)
        x = np.stack([r.inputs(rgb, p) for rgb, p in tracked])
        got = np.concatenate([r.read_inputs(x[:PART_BATCH]), r.read_inputs(x[PART_BATCH:])])
        assert np.abs(got - want).max() < tol, bf16
    assert np.ptp(want[:, 0]) > 0.1  # the frames hold a blink: the readings are not all alike


def test_the_rig_reads_each_crop_and_its_mirror_image(franck):
    """The weights and head rotation are the mean of the crop's reading and its mirror image's mapped back
    (sides swapped, rotation S R S); landmarks and face score are the crop's own, so tracking is as without.
    Compiled for inference (frozen, fused), the network reads as the plain one does."""
    from perfcap.face.rig import RigTracker
    from perfcap.face.rig_train import MIRROR_6D, mirror_controls
    from perfcap.face.video import iter_frames

    t = RigTracker(eyes=False)
    _, rgb = next(iter_frames(franck, 4400, 4401))
    crop, _, _ = t.acquire(rgb)
    from perfcap.face.augment import normalize, to_gray
    from perfcap.face.crop import crop_matrix, warp

    x = torch.from_numpy(normalize(to_gray(warp(rgb, crop_matrix(crop, t.size), t.size))))[None, None]
    with torch.inference_mode():
        p, logit, w, r = t.net(x)
        p0, logit0, w0, r0 = t.model(x)
        _, _, wm, rm = t.model(torch.flip(x, dims=[-1]))
    c = torch.from_numpy(mirror_controls(t.names))
    assert torch.allclose(p, p0, atol=1e-4) and torch.allclose(logit, logit0, atol=1e-4)
    assert torch.allclose(w, (w0 + wm[:, c]) / 2, atol=1e-4)
    assert torch.allclose(r, (r0 + rm * torch.from_numpy(MIRROR_6D)) / 2, atol=1e-4)
    assert not torch.allclose(w, w0, atol=1e-2)  # the mirror reading does change the weights
    plain = RigTracker(eyes=False, mirror=False)
    with torch.inference_mode():
        assert all(torch.allclose(a, b, atol=1e-4) for a, b in zip(plain.net(x), t.model(x)))


@pytest.mark.parametrize("key", ["eyes", "mouth"])
def test_rig_reads_each_part_with_its_network_unless_told_not_to(rig_json, tmp_path, franck, key):
    """``--no-eyes`` / ``--no-mouth``: the face network's own readings of the part (faster); the other
    controls and the head rotation are the same frame for frame. On franck's test split the eye network's
    blinks follow MediaPipe's, and the jaw read with the mouth network does."""
    from perfcap.face.parts import PARTS
    from perfcap.face.reference import shipped
    from perfcap.speech.controls import arkit_name

    c, _ = rig_json
    out = tmp_path / f"no_{key}.json"
    r = cli("rig", franck, "-o", out, "--start", STRETCH[0], "--max-frames", STRETCH[1] - STRETCH[0], "--quiet",
            "--threads", 1, f"--no-{key}")
    assert r.returncode == 0, r.stderr
    n = read(out)
    assert n.names == c.names
    names = {arkit_name(x) for x in PARTS[key].names}
    part = [k for k, name in enumerate(c.names) if name in names]
    rest = [k for k, name in enumerate(c.names) if name not in names and not name.startswith("headX")
            and name not in ("headY", "headZ")]  # the translation's model face blinks with the weights
    assert len(part) == {"eyes": 14, "mouth": 27}[key] and np.array_equal(c.values[:, rest], n.values[:, rest])
    assert np.abs(c.values[:, part] - n.values[:, part]).mean() > 0.005
    ref = shipped("franck_mediapipe")
    frames = np.arange(*STRETCH)
    for name in ("eyeBlinkLeft", "eyeBlinkRight") if key == "eyes" else ("jawOpen",):
        want = ref.scores[frames, ref.names.index(name)].astype(float)
        floor = 0.8 if key == "eyes" else 0.7
        assert pearson(c[name], want) > (max(floor, pearson(n[name], want)) if key == "eyes" else floor)
