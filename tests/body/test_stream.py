import numpy as np
import torch

from perfcap.body.data import Stream, split_takes
from perfcap.body.synth import lbs


def test_stream_batch_contents(small_db, layout):
    s = Stream(small_db, layout, batch=512, seed=0)
    b = s.sample()
    m = layout.num_markers
    assert b["markers"].shape == (512, m, 3) and b["visible"].shape == (512, m)
    assert b["joint_rot"].shape == (512, small_db.skeleton.num_joints, 3, 3)
    occluded = b["visible"] == 0
    assert occluded.any() and (b["markers"][occluded] == 0).all()
    # clean markers in the local frame are LBS of the local joints: the frame is one rigid transform
    w = s.weights[None, :, :, None]
    z = torch.where(w > 0, b["config"] / w.clamp_min(1e-9), 0.0)  # undo the pre-weighting
    clean = lbs(b["joint_rot"], b["joint_pos"], s.layout.joints, s.weights, z)
    torch.testing.assert_close(clean, b["clean"], atol=1e-3, rtol=0)
    # the reference joint (hips) sits near the frame origin, upright-ish
    hips = b["joint_pos"][:, small_db.skeleton.index("Hips")]
    assert hips.norm(dim=-1).median() < 10.0


def test_stream_repeatable(small_db, layout):
    a = Stream(small_db, layout, batch=64, seed=7).sample()
    b = Stream(small_db, layout, batch=64, seed=7).sample()
    c = Stream(small_db, layout, batch=64, seed=8).sample()
    assert torch.equal(a["markers"], b["markers"])
    assert not torch.equal(a["markers"], c["markers"])


def test_split_holds_out_whole_takes(small_db):
    tr, va = split_takes(small_db, 0.25, seed=0)
    assert len(va) > 0 and len(tr) > 0
    assert not set(small_db.take[tr]) & set(small_db.take[va])
    assert len(tr) + len(va) == small_db.num_frames


def test_given_configuration_is_off_the_true_one_only_when_asked(small_db, layout):
    from perfcap.body.data import NoiseConfig

    exact = Stream(small_db, layout, batch=64, seed=3).sample_world()
    found = Stream(small_db, layout, batch=64, seed=3, noise=NoiseConfig(config_input=1.0)).sample_world()
    assert torch.equal(exact["clean"], found["clean"])  # the same actors and markers ...
    off = (found["config"] - exact["config"]).norm(dim=-1)[:, torch.as_tensor(layout.weights > 0)]
    assert 0.3 < off.mean() < 2.5 and off.max() < 8.0  # ... but the given offsets are off by part of a draw (cm)
