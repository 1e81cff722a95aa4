"""The solve pipeline with the shipped model on a real capture (CMU 85_02, a slice), and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from perfcap.anim.bvh import read_bvh
from perfcap.anim.skeleton import fk
from perfcap.body.c3d import MarkerTake, read_markers, write_markers
from perfcap.body.solve import DEFAULT_MODEL, load_solver
from perfcap.cli.main import main
from perfcap.config import shared_path
from perfcap.testing.crafted import Payload


@pytest.fixture(scope="module")
def cmu_slice(tmp_path_factory) -> tuple:
    take = read_markers(shared_path("data", "mocap", "real", "85_02.c3d"))
    part = MarkerTake(take.names, take.positions[:240], take.missing[:240], take.rate_hz)
    path = tmp_path_factory.mktemp("take") / "85_02_head.npz"
    write_markers(path, part)
    return path, part


def test_shipped_model_solves_a_real_take(cmu_slice, tmp_path, capsys):
    path, part = cmu_slice
    out, report = tmp_path / "solved.bvh", tmp_path / "report.json"
    assert main(["body", "solve", str(path), "-o", str(out), "--report", str(report)]) == 0
    bvh = read_bvh(out)
    assert bvh.num_frames == 240 and abs(bvh.fps - 120.0) < 1e-3
    rot, pos = bvh.local_pose()
    _, g = fk(rot, pos, bvh.skeleton.parents)
    names = bvh.skeleton.names
    head, toes = g[:, names.index("Head"), 1], g[:, [names.index("Toes_L"), names.index("Toes_R")], 1].min(1)
    assert np.all(head - toes > 100)  # an upright person, Y up, cm
    # bones keep their length over the take
    lengths = np.linalg.norm(g[:, names.index("Hand_L")] - g[:, names.index("LowerArm_L")], axis=-1)
    assert lengths.std() < 1e-3
    rep = json.loads(report.read_text())
    assert rep["frames"] == 240 and rep["used_fraction"] > 0.95
    # markers re-synthesized from the solved skeleton sit near the observed ones
    assert rep["marker_error_mm"]["median"] < 35.0


def test_refinement_brings_markers_closer(cmu_slice, tmp_path):
    path, _ = cmu_slice
    med = {}
    for flag in ([], ["--no-refine"]):
        out, report = tmp_path / f"s{len(flag)}.bvh", tmp_path / f"r{len(flag)}.json"
        assert main(["body", "solve", str(path), "-o", str(out), "--report", str(report), *flag]) == 0
        assert read_bvh(out).num_frames == 240
        med[bool(flag)] = json.loads(report.read_text())["marker_error_mm"]["median"]
    # the network alone is in the right place; the fit to this actor's markers takes off a good part more
    assert med[True] < 60.0 and med[False] < 0.8 * med[True]


def test_bvh_gz_output_is_gzip(cmu_slice, tmp_path):
    path, _ = cmu_slice
    out = tmp_path / "solved.bvh.gz"
    assert main(["body", "solve", str(path), "-o", str(out), "--no-refine"]) == 0
    assert out.read_bytes()[:2] == b"\x1f\x8b"  # the gzip magic, not plain text
    assert read_bvh(out).num_frames == 240


def test_solver_model_file_is_the_shipped_one():
    s = load_solver()
    assert DEFAULT_MODEL.stat().st_size < 50e6
    assert s.layout.num_markers == 41 and s.model.cfg.num_markers == 41


def test_bad_inputs_are_one_clear_error(cmu_slice, tmp_path, capsys):
    path, part = cmu_slice
    bad = tmp_path / "garbage.c3d"
    bad.write_bytes(b"not a c3d file at all" * 10)
    assert main(["body", "solve", str(bad), "-o", str(tmp_path / "x.bvh")]) == 2
    assert "garbage.c3d" in capsys.readouterr().err
    # no label of the layout
    other = MarkerTake([f"M{i}" for i in range(5)], np.zeros((10, 5, 3)), np.zeros((10, 5), bool), 120.0)
    write_markers(tmp_path / "other.npz", other)
    assert main(["body", "solve", str(tmp_path / "other.npz"), "-o", str(tmp_path / "x.bvh")]) == 2
    assert "no marker label matches" in capsys.readouterr().err
    # too few markers: only three labelled markers seen
    few = MarkerTake(part.names, part.positions.copy(), np.ones_like(part.missing), part.rate_hz)
    few.missing[:, :3] = False
    write_markers(tmp_path / "few.npz", few)
    assert main(["body", "solve", str(tmp_path / "few.npz"), "-o", str(tmp_path / "x.bvh")]) == 2
    assert "too few" in capsys.readouterr().err
    # NaN samples are treated as missing, not a crash
    nan = MarkerTake(part.names, part.positions.copy(), part.missing.copy(), part.rate_hz)
    nan.positions[::7, 5] = np.nan
    write_markers(tmp_path / "nan.npz", nan)
    assert main(["body", "solve", str(tmp_path / "nan.npz"), "-o", str(tmp_path / "nan.bvh")]) == 0
    # never over the input
    before = path.read_bytes()
    assert main(["body", "solve", str(path), "-o", str(path)]) == 2
    assert path.read_bytes() == before
    assert not list(tmp_path.glob(".x.*"))  # no temp files left behind


def test_crafted_model_file_is_refused_without_running_code(cmu_slice, tmp_path, capsys):
    import torch

    marker = tmp_path / "pwned"
    bad = tmp_path / "solver.pt"
    torch.save({"model_cfg": {}, "model": {}, "extra": Payload(marker)}, bad)
    path, _ = cmu_slice
    assert main(["body", "solve", str(path), "-o", str(tmp_path / "x.bvh"), "--model", str(bad)]) == 2
    assert "refused" in capsys.readouterr().err and not marker.exists()
    (tmp_path / "junk.pt").write_bytes(b"\x80\x02junk")
    assert main(["body", "solve", str(path), "-o", str(tmp_path / "x.bvh"), "--model", str(tmp_path / "junk.pt")]) == 2
    assert main(["body", "solve", str(path), "-o", str(tmp_path / "x.bvh"), "--model", str(tmp_path)]) == 2


def test_on_track_judges_scattered_frames_as_each_run_alone(cmu_slice):
    """A plan's scattered frames are tested in one pass (windows laid end to end): the verdicts must be
    those of testing each run of frames on its own, and a ghost sample must still be caught."""
    from perfcap.body.c3d import TakeFrames
    from perfcap.body.solve import SolveConfig, _runs, on_track

    _, part = cmu_slice
    pos, miss = part.positions.copy(), part.missing.copy()
    pos[100, 5] += 30.0  # a ghost: one sample 30 cm off its track
    miss[100, 5] = False
    take = TakeFrames(pos, miss)
    frames = np.unique(np.r_[0, 1, 2, 40, 41, 99, 100, 101, 102, 150, 151, 152, 153, 160, 238, 239])
    vis, x, m = on_track(take, frames, part.rate_hz, SolveConfig())
    parts = [on_track(take, np.arange(a, b), part.rate_hz, SolveConfig()) for a, b in _runs(frames)]
    np.testing.assert_array_equal(vis, np.concatenate([p[0] for p in parts]))
    np.testing.assert_array_equal(x, pos[frames])
    np.testing.assert_array_equal(m, miss[frames])
    assert not vis[list(frames).index(100), 5]  # the ghost
    assert vis[~m].mean() > 0.95  # the real samples around it stay


def test_the_plans_configuration_check_runs_the_network_on_the_bone_frames_only(cmu_slice, monkeypatch):
    """The check between the configuration network's offsets and the fit's compares marker fits on the
    bone frames: the network's passes for it cover those frames, not the whole plan sample."""
    from perfcap.body import solve as S
    from perfcap.body.c3d import TakeFrames

    _, part = cmu_slice
    seen, run = [], S.run_network
    monkeypatch.setattr(S, "run_network", lambda solver, x, *a, **k: (seen.append(len(x)), run(solver, x, *a, **k))[1])
    cfg = S.SolveConfig(plan_frames=200, bone_frames=50)
    plan = S.plan_take(load_solver(), TakeFrames(part.positions, part.missing), part.rate_hz, cfg)
    assert seen == [200, 50, 50]  # the first pass on the plan's sample, then one pass per configuration tried
    assert np.isfinite(plan.config).all() and (plan.skeleton.bone_lengths() > 0).sum() > 15
