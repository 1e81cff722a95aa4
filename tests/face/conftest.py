import numpy as np
import pytest

from perfcap.config import REPO_ROOT, shared_path

MODEL = REPO_ROOT / "models" / "face" / "franck.pt"
LABELS = REPO_ROOT / "models" / "face" / "franck_labels.npz"


@pytest.fixture(scope="session")
def franck():
    """The per-actor video, read in place from the shared folder (a clear error if it is missing)."""
    return shared_path("data", "face", "franck.mp4")


@pytest.fixture(scope="session")
def labels():
    from perfcap.face.labels import load_labels

    return load_labels(LABELS)


@pytest.fixture(scope="session")
def tracker():
    from perfcap.face.track import Tracker

    return Tracker(MODEL)


def write_video(path, frames, fps=24):
    from perfcap.face.video import VideoWriter

    h, w = frames[0].shape[:2]
    with VideoWriter(path, fps, w, h) as vw:
        for f in frames:
            vw.write(f)
    return path


@pytest.fixture(scope="session")
def noise_video(tmp_path_factory, franck):
    """A short video with no face anywhere: random noise frames, then franck's background (the wall and
    the camera at the left edge, no face) blown up to full frame."""
    import cv2

    from perfcap.face.video import read_frames

    rng = np.random.default_rng(0)
    frames = []
    for _ in range(3):
        n = rng.uniform(0, 255, (36, 45, 3)).astype(np.float32)
        frames.append(np.clip(cv2.resize(n, (360, 288)), 0, 255).astype(np.uint8))
    _, ims = read_frames(franck, [0, 1, 2])
    frames += [np.ascontiguousarray(cv2.resize(im[40:260, :90], (360, 288))) for im in ims]
    return write_video(tmp_path_factory.mktemp("noise") / "noface.mp4", frames)
