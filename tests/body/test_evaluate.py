"""``perfcap body evaluate``: report keys, plot, noise ordering, neural path with a tiny model, held-out takes."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from perfcap.body import evaluate as E
from perfcap.cli.main import main
from perfcap.errors import PerfcapError

torch.set_num_threads(1)

TOP_KEYS = {"solver", "noise", "seed", "model", "configuration", "solve_config", "actors", "layout", "proportions", "num_takes", "frames", "position_mm",
            "orientation_deg", "marker_mm", "jitter", "per_joint", "missing_fraction", "solve_s",
            "solve_frames_per_s", "takes"}
TAKE_KEYS = {"name", "path", "frames", "rate_hz", "actor", "missing_fraction", "solve_s", "position_mm", "orientation_deg",
             "marker_mm", "jitter"}
JITTER_KEYS = {"solved_mm_per_frame2", "truth_mm_per_frame2", "ratio"}


def _check_stats(s: dict) -> None:
    assert set(s) == set(E.STAT_KEYS)
    assert s["median"] <= s["p90"] <= s["p99"] <= s["p99_99"] <= s["max"]


def _check_report(rep: dict, n_takes: int) -> None:
    assert TOP_KEYS <= set(rep)
    assert rep["num_takes"] == n_takes == len(rep["takes"])
    for k in ("position_mm", "orientation_deg", "marker_mm"):
        _check_stats(rep[k])
    assert set(rep["jitter"]) == JITTER_KEYS
    assert "Hips" in rep["per_joint"] and "joint_Root" not in rep["per_joint"]
    for v in rep["per_joint"].values():
        _check_stats(v["position_mm"])
        _check_stats(v["orientation_deg"])
    for t in rep["takes"]:
        assert set(t) == TAKE_KEYS


def test_documented_keys_are_the_reported_ones():
    doc = E.__doc__
    for k in TOP_KEYS | TAKE_KEYS | JITTER_KEYS | set(E.STAT_KEYS):
        assert f'"{k}"' in doc or f"``{k}``" in doc, k
    text = (Path(__file__).resolve().parents[2] / "docs" / "body-evaluate.md").read_text()
    for k in TOP_KEYS | JITTER_KEYS | set(E.STAT_KEYS):
        assert re.search(rf"\b{k}\b", text), k


def test_baseline_none_beats_paper_noise(bandai_takes):
    take = [next(p for p in bandai_takes if "kick" in p)]
    clean = E.evaluate_takes(take, solver="baseline", noise="none", max_frames=20)
    noisy = E.evaluate_takes(take, solver="baseline", noise="paper", max_frames=20)
    for rep in (clean, noisy):
        _check_report(rep, 1)
        assert rep["frames"] == 20
    assert clean["missing_fraction"] == 0.0 and noisy["missing_fraction"] > 0.0
    assert clean["position_mm"]["mean"] < 5.0
    assert clean["position_mm"]["mean"] < noisy["position_mm"]["mean"]
    assert clean["marker_mm"]["mean"] < noisy["marker_mm"]["mean"]
    # same seed, same take: the same markers for every solver call
    a = E.make_case(take[0], E.read_layout(), "paper", seed=0, max_frames=20)
    b = E.make_case(take[0], E.read_layout(), "paper", seed=0, max_frames=20)
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.config, b.config)


@pytest.mark.parametrize("noise", ["jitter", "gaps", "swaps", "all"])
def test_other_noises_corrupt(noise):
    clean = np.random.default_rng(1).normal(0, 30, (600, 41, 3))
    pos, missing = E.corrupt_markers(clean, noise, 3)
    assert pos.shape == clean.shape and missing.shape == clean.shape[:2]
    if noise in ("gaps", "all"):
        assert missing.any()
    if noise in ("jitter", "swaps", "all"):
        assert np.abs(pos - clean)[~missing].max() > 0.0
    assert np.all(pos[missing] == 0.0)


def test_cli_writes_json_and_plot(bandai_takes, tmp_path, capsys):
    take = next(p for p in bandai_takes if "walk" in p)
    out_j, out_p = tmp_path / "report.json", tmp_path / "errors.png"
    rc = main(["body", "evaluate", "--solver", "baseline", "--noise", "jitter", "--takes", take,
               "--max-frames", "10", "--report", str(out_j), "--plot", str(out_p)])
    assert rc == 0
    rep = json.loads(out_j.read_text())
    _check_report(rep, 1)
    assert out_p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "position mm" in capsys.readouterr().out
    assert not list(tmp_path.glob(".*"))  # atomic writes leave no temporaries


def test_cli_bad_input(tmp_path, capsys):
    assert main(["body", "evaluate", "--solver", "baseline", "--report", str(tmp_path / "r.json")]) == 2
    assert "--takes" in capsys.readouterr().err
    assert main(["body", "evaluate", "--solver", "baseline", "--takes", str(tmp_path / "nope.bvh")]) == 2
    with pytest.raises(PerfcapError, match="unknown noise"):
        E.evaluate_takes(["x.bvh"], solver="baseline", noise="loud")


@pytest.fixture(scope="module")
def tiny_model(small_db_path, tmp_path_factory):
    from perfcap.body.train import TrainConfig, export_model, train

    out = tmp_path_factory.mktemp("tiny")
    cfg = TrainConfig(database=str(small_db_path), out_dir=str(out / "run"), steps=30, batch=64, width=64,
                      blocks=1, lr=3e-3, warmup=5, checkpoint_every=30, log_every=10, val_batches=1,
                      norm_batches=4, threads=1, bf16=False, val_fraction=0.25)
    train(cfg, progress=False)
    return export_model(out / "run" / "checkpoint.pt", out / "model.pt")


def test_neural_solver_finds_the_configuration_unless_told(tiny_model, bandai_takes):
    found = E.evaluate_takes(bandai_takes[:1], solver="neural", noise="paper", model_path=tiny_model, max_frames=30)
    known = E.evaluate_takes(bandai_takes[:1], solver="neural", noise="paper", model_path=tiny_model, max_frames=30,
                             known_config=True)
    for rep in (found, known):
        _check_report(rep, 1)
        assert np.isfinite(rep["position_mm"]["mean"]) and rep["model"] == str(tiny_model)
        assert rep["solve_config"]["calibrate"] is True and rep["solve_config"]["max_gap_s"] == 0.1
    assert found["configuration"] == "found" and known["configuration"] == "known"
    # The same markers either way; only what the solver was told differs.
    assert found["position_mm"]["mean"] != known["position_mm"]["mean"]


def test_actor_takes_calibrate_on_one_and_solve_the_others(tiny_model, bandai_takes):
    rep = E.evaluate_takes(bandai_takes[:3], solver="neural", noise="paper", model_path=tiny_model, max_frames=30,
                           actor_takes=3)
    assert rep["configuration"] == "actor" and rep["proportions"] is True
    (actor,) = rep["actors"].values()
    assert len(actor["takes"]) == 2 and actor["calibration_take"] not in actor["takes"]
    _check_report(rep, 2)
    assert {t["name"] for t in rep["takes"]} == set(actor["takes"]) and {t["actor"] for t in rep["takes"]} == {0}
    with pytest.raises(PerfcapError, match="at least 2 takes"):
        E.evaluate_takes(bandai_takes[:1], model_path=tiny_model, max_frames=10, actor_takes=2)


def test_held_out_takes_are_the_models(tiny_model, small_db):
    from perfcap.body.data import split_takes

    names = E.held_out_take_names(tiny_model, split="val")
    _, val = split_takes(small_db, 0.25, seed=0)
    assert names == [small_db.take_names[i] for i in np.unique(small_db.take[val])]
    paths = E.find_takes(names)
    assert [Path(p).name.split(".")[0] for p in paths] == names
    with pytest.raises(PerfcapError, match="without a test split"):
        E.held_out_take_names(tiny_model, split="test")
    with pytest.raises(PerfcapError, match="not found"):
        E.find_takes(["no-such-take"])
    assert E.pick_evenly(list(range(10)), 3) == [0, 4, 9] and E.pick_evenly([1, 2], None) == [1, 2]


def test_group_split_keeps_near_duplicates_on_one_side(small_db):
    from perfcap.body.data import split_groups, take_group

    sides = split_groups(small_db, 0.25, 0.25, seed=0)
    assert sum(len(v) for v in sides.values()) == small_db.num_frames
    groups = {k: {take_group(small_db.take_names[i]) for i in np.unique(small_db.take[v])} for k, v in sides.items()}
    assert groups["val"] and groups["test"] and groups["train"]
    assert not (groups["train"] & groups["test"]) and not (groups["train"] & groups["val"])
    assert not (groups["val"] & groups["test"])
    assert take_group("dataset-2_walk_feminine_007") == "dataset-2_walk_feminine"
