"""The configuration network: sets of frames of one actor, and what it learns from them."""

import numpy as np
import pytest
import torch

from perfcap.body.config_net import ConfigNet, ConfigNetConfig, frame_features
from perfcap.body.data import Stream


def test_sets_are_one_actor_in_frames_of_one_take(small_db, layout):
    s = Stream(small_db, layout, batch=8, seed=0)
    b = s.sample_sets(6, 16)
    m = layout.num_markers
    assert b["markers"].shape == (6, 16, m, 3) and b["visible"].shape == (6, 16, m)
    assert b["config"].shape == (6,) + layout.offsets.shape
    takes = small_db.take[b["frame"].numpy()]
    assert (takes == takes[:, :1]).all()  # each set within one take ...
    assert len(np.unique(takes[:, 0])) > 1 or len(small_db.take_names) == 1  # ... not always the same
    # the markers of a set are its one actor's offsets skinned onto its frames, moved only by the noise
    assert (b["markers"][b["visible"] == 0] == 0).all()
    assert not torch.equal(b["config"][0], b["config"][1])


def test_features_show_the_true_offsets_from_the_true_joints(small_db, layout):
    """From exact joints and clean markers, the shown offsets are the configuration's change from the mean."""
    s = Stream(small_db, layout, batch=32, seed=1)
    w = s.sample_world()
    clean, z = w["clean"], w["config"]
    vis = torch.ones(clean.shape[:2])
    lay = s.layout
    mu = torch.as_tensor(lay.offsets[:, 0], dtype=torch.float32)
    f = frame_features(clean, vis, w["joint_rot"], w["joint_pos"], torch.as_tensor(lay.joints),
                       torch.as_tensor(lay.weights, dtype=torch.float32), mu, clamp_cm=100.0)
    m = lay.num_markers
    shown = f[:, 3 * m:6 * m].reshape(-1, m, 3)
    single = torch.as_tensor(lay.weights[:, 1:].sum(1) == 0)
    torch.testing.assert_close(shown[:, single], (z[:, :, 0] - mu)[:, single], atol=1e-3, rtol=0)
    assert torch.equal(f[:, 6 * m:], vis)


def test_config_net_base_is_the_average_shown_offset():
    net = ConfigNet(ConfigNetConfig(num_markers=3, num_influences=2, width=8))
    x = torch.zeros(1, 4, 21)
    x[0, :, 9:18] = torch.arange(4.0)[:, None]  # shown offsets 0, 1, 2, 3 cm ...
    x[0, :, 18:] = torch.tensor([1.0, 1.0, 0.0, 0.0])[:, None]  # ... of which frames 0 and 1 are seen
    x[0, 2:, 9:18] = 0.0  # unseen frames carry zeros, as frame_features writes them
    base = net.base(x).reshape(3, 2, 3)
    torch.testing.assert_close(base[:, 0], torch.full((3, 3), 0.5))
    assert (base[:, 1] == 0).all()


@pytest.fixture(scope="module")
def tiny_net(small_db_path, tmp_path_factory):
    from perfcap.body.train_config_net import ConfigNetTrainConfig, train

    out = tmp_path_factory.mktemp("cfgnet")
    cfg = ConfigNetTrainConfig(database=str(small_db_path), out_dir=str(out), steps=150, sets=8, frames=32,
                               width=64, lr=2e-3, warmup=10, checkpoint_every=150, log_every=50, val_batches=4,
                               bf16=False, threads=2, val_fraction=0.25, test_fraction=0.25)
    return train(cfg, progress=False), out / "checkpoint.pt"


def test_training_beats_the_average(tiny_net):
    m, ck = tiny_net
    assert m["val_rms_cm"] < m["base_rms_cm"] and m["val_rms_cm"] < m["prior_rms_cm"]
    assert ck.exists()


def test_model_file_carries_the_network_and_the_plan_uses_it(tiny_net, bandai_takes, tmp_path):
    from perfcap.body.evaluate import make_case
    from perfcap.body.solve import DEFAULT_MODEL, SolveConfig, _check_take, load_solver, plan_take

    ck = torch.load(tiny_net[1], weights_only=True)
    doc = torch.load(DEFAULT_MODEL, weights_only=True)
    assert {"config_net", "config_net_cfg", "first_pass"} <= set(doc)  # the shipped file has all three
    base = {k: v for k, v in doc.items() if not k.startswith(("config_net", "first_pass"))}  # a v2 file
    torch.save(base, tmp_path / "plain.pt")
    # The second pass as the first: the plan without the network must then be the plain file's.
    torch.save({**base, "config_net": ck["model"], "config_net_cfg": ck["model_cfg"], "first_pass": base["model"]},
               tmp_path / "with_net.pt")
    plain, with_net = load_solver(tmp_path / "plain.pt"), load_solver(tmp_path / "with_net.pt")
    assert plain.config_net is None and plain.first_pass is None
    assert with_net.config_net is not None and with_net.first_pass is not None
    case = make_case(bandai_takes[0], plain.layout, "paper", 0, max_frames=120)
    take = _check_take(plain, case.positions, case.missing)
    by_fit = plan_take(plain, take, case.rate_hz).config
    by_net = plan_take(with_net, take, case.rate_hz, SolveConfig(calibrate_net_check="none")).config
    off = SolveConfig(calibrate_net=False)
    np.testing.assert_allclose(plan_take(with_net, take, case.rate_hz, off).config, by_fit, atol=1e-6)
    assert np.abs(by_net - by_fit).max() > 0.05  # the network, not the fit, chose the offsets
    used = plain.layout.weights > 0
    assert np.abs(by_net - plain.layout.offsets)[used].max() < 15.0  # and stayed near the layout (cm)
    # By default the plan also solves with the fit's offsets and keeps whichever explains the markers better.
    chosen = plan_take(with_net, take, case.rate_hz).config
    assert np.allclose(chosen, by_net, atol=1e-6) or np.allclose(chosen, by_fit, atol=1e-6)


def test_found_configuration_batches(tiny_net, small_db, layout):
    """The second pass trains on the network's offsets; with a share below 1 the others get the truth moved."""
    from perfcap.body.train_config_net import Batches, ConfigNetTrainConfig, FoundConfigBatches
    from perfcap.body.solve import load_solver
    from perfcap.modelfile import build_model

    ck = torch.load(tiny_net[1], weights_only=True)
    net = build_model(lambda: ConfigNet(ConfigNetConfig(**ck["model_cfg"])), ck["model"], tiny_net[1], "a net")
    solver = load_solver()
    cfg = ConfigNetTrainConfig(sets=4, frames=16, bf16=False)

    def batch(share: float) -> tuple[dict, torch.Tensor]:
        s = Stream(small_db, layout, batch=8, seed=5)
        truth = Stream(small_db, layout, batch=8, seed=5).sample_sets(4, 16)["config"]
        return FoundConfigBatches(Batches(s, solver, cfg), net, per_set=2, share=share, moved=0.0)(), truth

    w = torch.as_tensor(layout.weights, dtype=torch.float32)[None, :, :, None]
    exact, truth = batch(0.0)
    assert exact["markers"].shape == (8, layout.num_markers, 3)
    torch.testing.assert_close(exact["config"], w * truth.repeat_interleave(2, 0))  # moved by 0: the truth
    found, _ = batch(1.0)
    assert (found["config"] - exact["config"]).abs().max() > 0.05  # the network's reading, not the truth
