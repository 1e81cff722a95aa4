"""One pipeline: the solve settings, layouts matched by name, actor profiles, batch solving (local and Ray),
and a CLI that starts without torch."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from perfcap.anim.bvh import read_bvh
from perfcap.body.c3d import MarkerTake, read_markers, write_markers
from perfcap.body.layout import write_layout
from perfcap.body.solve import SolveConfig, _refine_kw, frames_of, load_solver, solve
from perfcap.cli.main import main
from perfcap.config import shared_path
from perfcap.errors import PerfcapError


@pytest.fixture(scope="module")
def solver():
    return load_solver()


@pytest.fixture(scope="module")
def cmu(tmp_path_factory):
    """Two slices of the real CMU 85_02 capture (120 Hz), written as takes: one actor, one day."""
    take = read_markers(shared_path("data", "mocap", "real", "85_02.c3d"))
    d = tmp_path_factory.mktemp("day")
    paths = []
    for i, (a, b) in enumerate(((0, 180), (400, 520))):
        p = d / f"take{i}.npz"
        write_markers(p, MarkerTake(take.names, take.positions[a:b], take.missing[a:b], take.rate_hz))
        paths.append(p)
    return paths


def test_solve_config_loads_toml_and_refuses_what_it_does_not_know(tmp_path):
    p = tmp_path / "solve.toml"
    p.write_text("max_gap_s = 0.2\nrefine = false\nprecision = \"fp32\"\nplan_frames = 500\n")
    cfg = SolveConfig.load(p)
    assert cfg.max_gap_s == 0.2 and cfg.refine is False and cfg.plan_frames == 500 and cfg.bf16() is False
    assert SolveConfig.load(p).to_dict() == {**SolveConfig().to_dict(), "max_gap_s": 0.2, "refine": False,
                                             "precision": "fp32", "plan_frames": 500}
    for text, msg in (("max_gap = 3\n", "unknown settings max_gap"), ("refine = 3\n", "refine must be bool"),
                      ("precision = \"fp16\"\n", "precision must be"), ("max_gap_s = [\n", "not a TOML file of solve settings")):
        p.write_text(text)
        with pytest.raises(PerfcapError, match=msg):
            SolveConfig.load(p)
    with pytest.raises(PerfcapError, match="no such file"):
        SolveConfig.load(tmp_path / "none.toml")


def test_times_are_seconds_at_every_rate():
    cfg = SolveConfig()
    # 30 Hz gives the frame counts the pipeline was tuned with; 120 Hz the same spans of time.
    kw30, kw120 = _refine_kw(cfg, 30.0), _refine_kw(cfg, 120.0)
    assert (kw30["step"], kw30["smooth_frames"], kw30["ref_frames"]) == (1, 9, 7)
    assert (kw120["step"], kw120["smooth_frames"], kw120["ref_frames"]) == (4, 9, 7)
    assert frames_of(cfg.max_gap_s, 30.0) == 3 and frames_of(cfg.max_gap_s, 120.0) == 12
    assert frames_of(cfg.twist_hold_s, 30.0, odd=True) == 31 and frames_of(cfg.twist_hold_s, 120.0, odd=True) == 121


def test_reordered_layout_is_remapped_and_a_foreign_one_refused(solver, cmu, tmp_path):
    lay = solver.layout
    order = np.random.default_rng(0).permutation(lay.num_markers)
    from perfcap.body.layout import Layout

    shuffled = Layout([lay.names[i] for i in order], lay.joint_names, lay.joints[order], lay.weights[order],
                      lay.offsets[order])
    matched = shuffled.matched_to(lay)
    assert matched.names == lay.names and np.array_equal(matched.joints, lay.joints)
    assert np.allclose(matched.offsets, lay.offsets)
    write_layout(tmp_path / "shuffled.json", shuffled)
    outs = []
    for extra in ([], ["--layout", str(tmp_path / "shuffled.json")]):
        out = tmp_path / f"s{len(extra)}.bvh"
        assert main(["body", "solve", str(cmu[1]), "-o", str(out), "--no-refine", *extra]) == 0
        outs.append(read_bvh(out).motion)
    assert np.allclose(outs[0], outs[1], atol=1e-4)  # the same solve, whatever the file's order
    foreign = Layout(["XX1"] + shuffled.names[1:], lay.joint_names, shuffled.joints, shuffled.weights, shuffled.offsets)
    write_layout(tmp_path / "foreign.json", foreign)
    assert main(["body", "solve", str(cmu[1]), "-o", str(tmp_path / "f.bvh"), "--layout",
                 str(tmp_path / "foreign.json")]) == 2
    assert not (tmp_path / "f.bvh").exists()


def test_calibrated_actor_is_reused_by_solve(cmu, tmp_path, capsys):
    actor = tmp_path / "actor.json"
    assert main(["body", "calibrate", str(cmu[0]), "-o", str(actor), "--no-refine"]) == 0
    doc = json.loads(actor.read_text())
    assert doc["format"] == "perfcap-actor/1" and len(doc["markers"]) == 41 and doc["frames"] == 180
    out, rep = tmp_path / "b.bvh", tmp_path / "b.json"
    assert main(["body", "solve", str(cmu[1]), "-o", str(out), "--actor", str(actor), "--report", str(rep)]) == 0
    solved = read_bvh(out)
    # The actor's bone lengths are the ones the BVH carries.
    bones = np.linalg.norm(np.asarray(doc["bone_offsets"]), axis=-1)
    hand = solved.skeleton.names.index("Hand_L")
    assert abs(np.linalg.norm(solved.skeleton.offsets[hand]) - bones[doc["joints"].index("Hand_L")]) < 1e-3
    assert json.loads(rep.read_text())["marker_error_mm"]["median"] < 35.0
    # A damaged profile is one clear error.
    bad = dict(doc, offsets=doc["offsets"][:-1])
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    capsys.readouterr()
    assert main(["body", "solve", str(cmu[1]), "-o", str(tmp_path / "c.bvh"), "--actor", str(tmp_path / "bad.json")]) == 2
    assert "bad.json" in capsys.readouterr().err
    (tmp_path / "junk.json").write_text("{")
    assert main(["body", "solve", str(cmu[1]), "-o", str(tmp_path / "c.bvh"), "--actor", str(tmp_path / "junk.json")]) == 2


def test_an_actor_is_calibrated_on_several_takes_together(cmu, tmp_path, capsys):
    from perfcap.body.c3d import JoinedFrames, TakeFrames

    # The joined take reads as the takes laid end to end, whatever range is asked.
    a, b = (read_markers(p) for p in cmu)
    joined = JoinedFrames([TakeFrames(a.positions, a.missing), TakeFrames(b.positions, b.missing)])
    whole = np.concatenate([a.positions, b.positions])
    assert len(joined) == 300
    for lo, hi in ((0, 300), (170, 190), (180, 181), (0, 10), (290, 400)):
        np.testing.assert_array_equal(joined.read(lo, hi)[0], whole[lo:min(hi, 300)])
    actor = tmp_path / "actor.json"
    assert main(["body", "calibrate", str(cmu[0]), str(cmu[1]), "-o", str(actor), "--no-refine"]) == 0
    doc = json.loads(actor.read_text())
    assert doc["frames"] == 300 and str(cmu[1]) in doc["source"]
    assert main(["body", "solve", str(cmu[1]), "-o", str(tmp_path / "s.bvh"), "--actor", str(actor)]) == 0
    # A take of another rate is one clear error naming it, and nothing is written.
    slow = tmp_path / "slow.npz"
    write_markers(slow, MarkerTake(b.names, b.positions[::2], b.missing[::2], b.rate_hz / 2))
    capsys.readouterr()
    assert main(["body", "calibrate", str(cmu[0]), str(slow), "-o", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert "slow.npz" in err and "120 Hz" in err and "Traceback" not in err
    assert not (tmp_path / "x.json").exists()


def test_solve_batch_skips_done_takes_and_reports_a_broken_one(cmu, tmp_path, capsys):
    broken = tmp_path / "broken.c3d"
    broken.write_bytes(cmu[0].read_bytes()[:40])
    out = tmp_path / "day"
    args = ["body", "solve-batch", str(cmu[0]), str(broken), str(cmu[1]), "-o", str(out), "--no-refine"]
    assert main(args) == 1  # one take failed
    summary = json.loads((out / "summary.json").read_text())
    assert [s["status"] for s in summary] == ["solved", "failed", "solved"]
    assert "broken.c3d" in summary[1]["error"] or "c3d" in summary[1]["error"].lower()
    assert read_bvh(out / "take0.bvh").num_frames == 180 and read_bvh(out / "take1.bvh").num_frames == 120
    table = capsys.readouterr().out
    assert "3 takes: 2 solved, 0 already solved, 1 failed" in table
    # A second run (after a kill, say) solves only what is not done.
    (out / "take1.json").unlink()
    before = (out / "take0.bvh").stat().st_mtime_ns
    main(args)
    summary = json.loads((out / "summary.json").read_text())
    assert [s["status"] for s in summary] == ["skipped", "failed", "solved"]
    assert (out / "take0.bvh").stat().st_mtime_ns == before
    assert not list(out.glob(".*"))  # atomic writes: no temporaries left


def test_solve_batch_on_a_local_ray_cluster_of_two_workers(cmu, tmp_path):
    import ray  # installed by scripts/setup.sh (the [ray] extra): a missing Ray fails here, never skips
    from perfcap.body.batch import solve_batch

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        outcomes = solve_batch([str(p) for p in cmu], tmp_path / "ray", cfg=SolveConfig(refine=False),
                               ray_address="local")
        nodes = ray.nodes()
    finally:
        ray.shutdown()
    assert [o.status for o in outcomes] == ["solved", "solved"], [o.error for o in outcomes]
    assert sum(n["Resources"].get("CPU", 0) for n in nodes) == 2
    local = solve(load_solver(), *_positions(cmu[1]), 120.0, SolveConfig(refine=False))
    ray_bvh = read_bvh(tmp_path / "ray" / "take1.bvh")
    assert ray_bvh.num_frames == local.frames == 120


def _positions(path):
    from perfcap.body.c3d import map_to_layout

    take = read_markers(path)
    return map_to_layout(take, load_solver().layout)


def test_help_starts_without_torch():
    code = ("import sys, contextlib, io\nfrom perfcap.cli.main import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try: main(['body', 'solve', '--help'])\n    except SystemExit: pass\n"
            "assert 'torch' not in sys.modules, 'torch imported for --help'\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_gap_fills_fill_what_they_should(cmu):
    from perfcap.body import gaps

    take = read_markers(cmu[0])
    x = take.positions[:120].astype(np.float64)
    seen = np.ones(x.shape[:2], bool)
    seen[40:70, 30] = False  # a 0.25 s gap of one marker, and a gap at the end of another
    seen[100:, 5] = False
    for method in ("linear", "spline", "rigid"):
        filled, was = gaps.fill(x, seen, method, max_gap=40)
        assert was[40:70, 30].all() and not was[seen].any(), method
        err = np.linalg.norm(filled[40:70, 30] - x[40:70, 30], axis=-1)
        assert err.max() < 6.0, (method, err.max())  # cm: a real track is recovered
        assert was[100:, 5].any() == (method == "rigid")  # only rigid fill reaches past the last sample
    short, was = gaps.fill(x, seen, "linear", max_gap=10)
    assert not was[40:70, 30].any()  # longer than allowed: left to the network
    none, was = gaps.fill(x, seen, "none", max_gap=40)
    assert not was.any() and np.array_equal(none, x)


def test_real_gap_patterns_on_a_real_take(cmu, capsys):
    from perfcap.body.gapcheck import gap_patterns, transplant

    pats = gap_patterns(300, 41, 120.0)
    assert set(pats) == {"production", "basket", "racing"}
    for m in pats.values():
        assert m.shape == (300, 41) and 0 < m.mean() < 0.5
    # a column never seen is a marker the capture did not have, not an occlusion
    mask = np.zeros((10, 3), bool)
    mask[:, 1] = True
    assert not transplant(mask, 120.0, 20, 6, 120.0).any()
    assert main(["body", "evaluate-gaps", "--takes", str(cmu[0]), "--fills", "none,linear:0.1",
                 "--max-frames", "180", "--no-refine"]) == 0
    out = capsys.readouterr().out
    assert "racing / linear 0.1 s" in out and "production / none 0 s" in out


def test_solve_batch_in_two_local_processes(cmu, tmp_path):
    from perfcap.body.batch import solve_batch

    outcomes = solve_batch([str(p) for p in cmu], tmp_path / "jobs", cfg=SolveConfig(refine=False), jobs=2)
    assert [o.status for o in outcomes] == ["solved", "solved"], [o.error for o in outcomes]
    assert read_bvh(tmp_path / "jobs" / "take0.bvh").num_frames == 180


def test_the_configuration_check_compares_after_a_marker_fit_on_a_real_take(solver):
    """The second half of the real HDM05 take: the network's offsets and the fit's explain the markers
    almost equally before a marker fit (median 41.3 against 41.0 mm), and the fit's, which the first rule
    kept, solve it worse. Compared after one marker fit of each, the network's are kept: the take's marker
    error drops from 41 to 29 mm (measured on an AMD EPYC)."""
    from perfcap.body.c3d import take_frames

    whole, rate = take_frames(shared_path("data", "mocap", "real", "HDM_mm_01-02_03_120.c3d"), solver.layout)
    x, miss = whole.read(len(whole) // 2, len(whole))
    err = {}
    for rule in ("marker_fit", "network"):
        res = solve(solver, x, miss, rate, SolveConfig(calibrate_check_by=rule), keep=False)
        err[rule] = res.summary()["marker_error_mm"]["mean"]
        by_marker = res.summary()["marker_error_by_marker_mm"]
        assert list(by_marker) == solver.layout.names
        # The shin marker this studio places far from the layout's place stands out, as it should.
        worst = dict(res.worst_markers(3))
        assert worst.get("RSHN", 0.0) > 3 * np.median(list(by_marker.values())), res.worst_markers()
    assert err["marker_fit"] < 32.0 < 38.0 < err["network"], err


def test_the_check_rule_is_one_of_two(tmp_path):
    p = tmp_path / "solve.toml"
    p.write_text('calibrate_check_by = "median"\n')
    with pytest.raises(PerfcapError, match="calibrate_check_by must be marker_fit or network"):
        SolveConfig.load(p)
