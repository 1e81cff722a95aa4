"""The shipped MediaPipe readings (models/face/reference/) and the reader's helpers; none needs MediaPipe."""

import numpy as np
import pytest

from perfcap.config import shared_path
from perfcap.errors import PerfcapError
from perfcap.face.reference import (MEDIAPIPE_NAMES, SHIPPED, Reference, auc, load_reference, photo_pairs,
                                    run_blendshapes, save_reference, shipped, smile, to_ict_names)
from perfcap.face.video import video_info

CLIPS = ["liveportrait_d3", "liveportrait_d6", "liveportrait_d9", "liveportrait_d13",
         "mediapipe_selfie_segmentation_web"]
VIDEOS = {"franck_mediapipe": ("franck.mp4",)} | {f"more_{c}_mediapipe": ("more", "videos", f"{c}.mp4")
                                                  for c in CLIPS}


@pytest.mark.parametrize("stem", sorted(VIDEOS))
def test_shipped_video_reading_covers_every_frame(stem):
    ref = shipped(stem)
    info = video_info(shared_path("data", "face", *VIDEOS[stem]))
    assert ref.names == list(MEDIAPIPE_NAMES) and len(ref.names) == 52
    assert ref.frames.tolist() == list(range(info.n_frames))
    assert ref.fps == info.fps
    assert ref.scores.shape == (info.n_frames, 52) and ref.matrix.shape == (info.n_frames, 4, 4)
    assert ref.found.all()  # MediaPipe found the face in every frame of all six videos
    s = ref.scores[ref.found]
    assert np.isfinite(s).all() and s.min() >= 0 and s.max() <= 1
    assert np.isfinite(ref.matrix[ref.found]).all()
    assert "FaceLandmarker" in ref.meta["settings"] and "VIDEO" in ref.meta["settings"]


def test_franck_blinks_and_talks():
    ref = shipped("franck_mediapipe")
    for side in ("Left", "Right"):
        closed = ref.column(f"eyeBlink{side}") > 0.5
        assert 100 < closed.sum() < 600  # 257 and 323 of 4800 frames: blinks, not a closed or stuck eye
    jaw = ref.column("jawOpen")
    assert jaw.max() > 0.3 and np.percentile(jaw, 10) < 0.1  # he talks: the jaw opens and closes


def test_shipped_photos_separate_smiles():
    ref = shipped("photos_mediapipe")
    assert len(ref.images) == len(ref.frames) == 120 and ref.fps == 0.0
    assert ref.frames.tolist() == list(range(120))
    assert ref.images == sorted(ref.images) and ref.images[0] == "frl_001_03_neutral.jpg"
    people, neu, smi = photo_pairs(ref)
    assert len(people) == 60
    assert all(ref.images[i].endswith("neutral.jpg") for i in neu)
    assert all(ref.images[i].startswith(p) and ref.images[i].endswith("smiling.jpg") for p, i in zip(people, smi))
    s = smile(ref)
    assert np.isfinite(s[neu]).all() and np.isfinite(s[smi]).all()
    assert auc(s[smi], s[neu]) > 0.9  # 0.949 as shipped
    assert (s[smi] > s[neu]).mean() > 0.9  # each person smiles more in the smiling photo


def test_auc():
    assert auc(np.array([2.0, 3.0]), np.array([0.0, 1.0])) == 1.0
    assert auc(np.array([0.0, 1.0]), np.array([2.0, 3.0])) == 0.0
    assert auc(np.array([1.0]), np.array([1.0])) == 0.5  # a tie counts half
    assert auc(np.array([1.0, 3.0]), np.array([2.0])) == 0.5
    rng = np.random.default_rng(0)
    pos, neg = rng.normal(1, 1, 300), rng.normal(0, 1, 200)
    # Mann-Whitney from ranks agrees
    ranks = np.argsort(np.argsort(np.concatenate([pos, neg]))) + 1
    u = ranks[:300].sum() - 300 * 301 / 2
    assert auc(pos, neg) == pytest.approx(u / (300 * 200))
    with pytest.raises(PerfcapError, match="non-finite"):
        auc(np.array([np.nan, 1.0]), np.array([0.0]))
    with pytest.raises(PerfcapError, match="at least one"):
        auc(np.array([]), np.array([0.0]))


def test_ict_names():
    ref = shipped("photos_mediapipe")
    ict, v = to_ict_names(ref.names, ref.scores)
    assert len(ict) == 53 and v.shape == (120, 53)  # every ICT-FaceKit expression has a MediaPipe source
    col = dict(zip(ict, v.T))
    np.testing.assert_array_equal(col["mouthSmile_L"], ref.column("mouthSmileLeft"))
    np.testing.assert_array_equal(col["eyeBlink_L"], ref.column("eyeBlinkLeft"))  # no side swap
    np.testing.assert_array_equal(col["eyeBlink_R"], ref.column("eyeBlinkRight"))
    np.testing.assert_array_equal(col["jawOpen"], ref.column("jawOpen"))
    for split in ("cheekPuff", "browInnerUp"):  # ARKit has these once, ICT per side
        np.testing.assert_array_equal(col[f"{split}_L"], ref.column(split))
        np.testing.assert_array_equal(col[f"{split}_R"], ref.column(split))
    assert "_neutral" not in ict
    # an explicit ICT list, in its order; a name with no source is left out
    ict2, v2 = to_ict_names(ref.names, ref.scores[:3], ["mouthSmile_R", "tongueOut", "cheekPuff_R"])
    assert ict2 == ["mouthSmile_R", "cheekPuff_R"] and v2.shape == (3, 2)


def _ref(n=5, images=False):
    rng = np.random.default_rng(2)
    scores = rng.uniform(0, 1, (n, 52)).astype(np.float32)
    found = np.ones(n, bool)
    found[1] = False
    scores[1] = np.nan
    matrix = np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
    matrix[1] = np.nan
    return Reference(list(MEDIAPIPE_NAMES), scores, found, np.arange(n) * 2 + 3, 0.0 if images else 24.0,
                     "data/face/x.mp4", {"settings": "s", "seconds": "1.00"}, matrix,
                     [f"p{i}.jpg" for i in range(n)] if images else None,
                     rng.uniform(0, 300, (n, 478, 3)).astype(np.float32))


@pytest.mark.parametrize("images", [False, True])
def test_save_load_roundtrip(tmp_path, images):
    ref = _ref(images=images)
    p = save_reference(ref, tmp_path / "r.npz")
    assert not list(tmp_path.glob(".*partial*"))  # written through atomic_path, nothing left beside it
    back = load_reference(p)
    assert back.names == ref.names and back.source == ref.source and back.meta == ref.meta
    assert back.fps == ref.fps and back.images == ref.images
    assert back.frames.tolist() == ref.frames.tolist() and back.found.tolist() == ref.found.tolist()
    assert back.scores.dtype == np.float32
    np.testing.assert_allclose(back.scores[ref.found], ref.scores[ref.found], atol=5e-4)  # float16 on disk
    assert np.isnan(back.scores[~ref.found]).all()
    np.testing.assert_array_equal(back.matrix, ref.matrix)
    assert back.landmarks is None  # not saved unless asked
    with_lm = load_reference(save_reference(ref, tmp_path / "l.npz", landmarks=True))
    np.testing.assert_allclose(with_lm.landmarks, ref.landmarks, rtol=1e-3)


def test_load_refuses_other_files(tmp_path):
    with pytest.raises(PerfcapError, match="no such file"):
        load_reference(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(PerfcapError, match="not a blendshape reference"):
        load_reference(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(PerfcapError, match="not a blendshape reference"):
        load_reference(tmp_path / "junk.npz")


def test_column_and_pairs_errors():
    ref = _ref()
    with pytest.raises(PerfcapError, match="no blendshape 'tongueOut'"):
        ref.column("tongueOut")
    with pytest.raises(PerfcapError, match="is a video"):
        photo_pairs(ref)


def test_run_blendshapes_argument_errors(tmp_path):
    # refused before any worker starts, so no labeller environment is needed
    with pytest.raises(PerfcapError, match="not both or neither"):
        run_blendshapes()
    with pytest.raises(PerfcapError, match="bad frame range"):
        run_blendshapes(video=tmp_path / "v.mp4", every=0)


def test_missing_labeller_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("PERFCAP_LABELLER_PYTHON", str(tmp_path / "no-python"))
    with pytest.raises(PerfcapError, match="labeller environment not found"):
        run_blendshapes(images=[tmp_path / "a.jpg"])


def test_shipped_files_are_small():
    total = sum(p.stat().st_size for p in SHIPPED.glob("*.npz"))
    assert len(list(SHIPPED.glob("*.npz"))) == 7 and total < 5_000_000
