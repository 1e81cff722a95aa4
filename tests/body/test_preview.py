"""Preview rendering: a short GIF and MP4 of a real Bandai take decode with the right frame count and size;
outputs never overwrite an input; bad arrays give a clear PerfcapError."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest
from PIL import Image

from perfcap.anim.bvh import read_bvh
from perfcap.anim.skeleton import fk
from perfcap.body.preview import bone_pairs, render_preview, save_preview_frame
from perfcap.config import shared_path
from perfcap.errors import PerfcapError

FRAMES = 20


@pytest.fixture(scope="module")
def take() -> Path:
    return shared_path("data", "mocap", "bandai-namco", "dataset-1", "dataset-1_bye_normal_001.bvh.gz")


@pytest.fixture(scope="module")
def arrays(take):
    """Skeleton, joints [20, J, 3], fake clean / corrupted markers [20, M, 3], occlusion [20, M], names."""
    bvh = read_bvh(take)
    rot, pos = bvh.local_pose()
    _, g = fk(rot[:FRAMES], pos[:FRAMES], bvh.skeleton.parents)
    rng = np.random.default_rng(0)
    clean = g[:, 1:] + np.array([0.0, 0.0, 6.0])  # one marker 6 cm in front of each joint
    occluded = rng.random(clean.shape[:2]) < 0.1
    corrupted = clean + rng.normal(scale=0.5, size=clean.shape)
    corrupted[occluded] = 0.0
    names = [f"M{k}" for k in range(clean.shape[1])]
    return bvh.skeleton, g, clean, corrupted, occluded, names


def _even(n: int) -> bool:
    return n % 2 == 0


def test_gif_decodes_with_frame_count_and_size(arrays, tmp_path):
    skel, g, clean, corr, occ, names = arrays
    out = render_preview(skel, g, clean, corr, occ, names, tmp_path / "p.gif", 30.0, show_names=True,
                         height_px=360)
    assert out == tmp_path / "p.gif" and out.exists()
    with Image.open(out) as im:
        assert im.format == "GIF"
        assert im.n_frames == FRAMES
        w, h = im.size
        assert h == 360 and 360 < w <= 1920
        im.seek(FRAMES - 1)
        last = np.asarray(im.convert("RGB"))
    assert last.std() > 5  # something is drawn
    assert not any(p.name.startswith(".p.") for p in tmp_path.iterdir())  # no temporary left behind


def test_mp4_decodes_with_frame_count_and_size(arrays, tmp_path):
    skel, g, clean, corr, occ, names = arrays
    out = render_preview(skel, g, clean, corr, occ, names, tmp_path / "p.mp4", 30.0, height_px=360)
    with av.open(str(out)) as c:
        stream = c.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(stream)]
        assert stream.codec_context.name == "h264"
        assert abs(float(stream.average_rate) - 30.0) < 1e-6
    assert len(frames) == FRAMES
    h, w, _ = frames[0].shape
    assert h == 360 and _even(w) and w > 360
    assert not np.array_equal(frames[0], frames[-1])  # the actor moves


def test_skeleton_only_and_still(arrays, tmp_path):
    skel, g, *_ = arrays
    render_preview(skel, g, None, None, None, None, tmp_path / "s.gif", 30.0)
    png = save_preview_frame(skel, g, None, None, None, None, 5, tmp_path / "s.png")
    with Image.open(png) as im:
        assert im.format == "PNG" and im.size[1] == 432


def test_still_shows_an_upright_person_from_the_front(arrays, tmp_path):
    """The left limbs (blue) appear on the viewer's right of the front view, the head above the feet."""
    skel, g, *_ = arrays
    png = save_preview_frame(skel, g, None, None, None, None, 0, tmp_path / "f.png")
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    front = img[:, : img.shape[1] // 2]  # the front view is on the left half
    blue = (np.abs(front - [0x1F, 0x77, 0xB4]).sum(-1) < 40)
    orange = (np.abs(front - [0xFF, 0x7F, 0x0E]).sum(-1) < 40)
    assert blue.sum() > 50 and orange.sum() > 50
    assert np.nonzero(blue)[1].mean() > np.nonzero(orange)[1].mean()  # left limbs on the viewer's right
    assert all(a != "joint_Root" for pair in bone_pairs(skel) for a in (skel.names[pair[0]], skel.names[pair[1]]))


def test_never_overwrites_an_input(arrays, take, tmp_path):
    skel, g, clean, corr, occ, names = arrays
    before = take.stat().st_mtime_ns, take.stat().st_size
    with pytest.raises(PerfcapError, match="refusing to write over the input"):
        render_preview(skel, g, clean, corr, occ, names, take, 30.0, inputs=[take])
    with pytest.raises(PerfcapError, match="refusing to write over the input"):
        save_preview_frame(skel, g, clean, corr, occ, names, 0, take, inputs=[take])
    assert (take.stat().st_mtime_ns, take.stat().st_size) == before
    # an input with a video name is protected too
    fake_input = tmp_path / "in.gif"
    fake_input.write_bytes(b"not really a gif")
    with pytest.raises(PerfcapError, match="refusing to write over the input"):
        render_preview(skel, g, None, None, None, None, fake_input, 30.0, inputs=[fake_input])
    assert fake_input.read_bytes() == b"not really a gif"


def test_bad_arguments(arrays, tmp_path):
    skel, g, clean, corr, occ, names = arrays
    with pytest.raises(PerfcapError, match=r"unknown output suffix .\.avi. \(known: \.mp4, \.gif\)"):
        render_preview(skel, g, None, None, None, None, tmp_path / "p.avi", 30.0)
    with pytest.raises(PerfcapError, match="global_pos"):
        render_preview(skel, g[:, :5], None, None, None, None, tmp_path / "p.gif", 30.0)
    with pytest.raises(PerfcapError, match="corrupted_markers"):
        render_preview(skel, g, clean, corr[:, :3], None, None, tmp_path / "p.gif", 30.0)
    with pytest.raises(PerfcapError, match="occluded"):
        render_preview(skel, g, clean, corr, occ[:5], None, tmp_path / "p.gif", 30.0)
    with pytest.raises(PerfcapError, match="marker names"):
        render_preview(skel, g, clean, corr, occ, names[:2], tmp_path / "p.gif", 30.0)
    with pytest.raises(PerfcapError, match="out of range"):
        save_preview_frame(skel, g, None, None, None, None, FRAMES, tmp_path / "p.png")
    assert not list(tmp_path.iterdir())


def test_real_markers_from_the_default_layout(take, tmp_path):
    """LBS markers of the shipped layout with the paper's noise, the way ``perfcap body preview`` draws them."""
    import torch

    from perfcap.body.corrupt import paper_noise
    from perfcap.body.layout import read_layout
    from perfcap.body.synth import lbs_layout

    bvh = read_bvh(take)
    layout = read_layout().for_skeleton(bvh.skeleton.names)
    rot, pos = bvh.local_pose()
    g_rot, g_pos = fk(rot[:FRAMES], pos[:FRAMES], bvh.skeleton.parents)
    clean = lbs_layout(g_rot, g_pos, layout)
    corrupted, occluded = paper_noise(torch.from_numpy(clean), torch.Generator().manual_seed(0))
    out = render_preview(bvh.skeleton, g_pos, clean, corrupted.numpy(), occluded.numpy(), layout.names,
                         tmp_path / "m.gif", bvh.fps, show_names=True, inputs=[take], height_px=360)
    with Image.open(out) as im:
        assert im.n_frames == FRAMES and im.size[1] == 360
    png = save_preview_frame(bvh.skeleton, g_pos, clean, corrupted.numpy(), occluded.numpy(), layout.names, 10,
                             tmp_path / "m.png")
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    green = np.abs(img - [0x2C, 0xA0, 0x2C]).sum(-1) < 60
    assert green.sum() > 41 * 4  # the clean marker rings are drawn
