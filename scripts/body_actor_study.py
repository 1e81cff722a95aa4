"""What an actor calibration gets wrong, and what more calibration data buys (issue 12, item 3).

``.venv/bin/python scripts/body_actor_study.py --split val|test [--actors N] [--decompose] [--report R.json]``

The actors of ``perfcap body evaluate --split S --actor-takes 4 --proportions`` (the same dealing of the
held-out takes, each actor one sampled marker configuration and proportions, the paper's noise), and the
same figure: joint position error (mm) over each actor's takes other than the one ``evaluate`` calibrates
on (its longest). Each such take is solved with an actor calibrated on

- ``one``: the actor's longest take (what ``evaluate --actor-takes`` reports);
- ``pool``: the actor's other takes laid end to end (leave one out; ``perfcap body calibrate A B C``);
- ``rom``: a range-of-motion take, :data:`ROM`, varied motions of the training split worn by the actor;
- ``self``: no actor, each take calibrating itself (the default solve);

and, with ``--decompose``, with the calibrated offsets or bone lengths swapped for the true ones.
``offsets_cm`` is the mean distance of a calibration's offsets from the truth over the layout's influences.
The calls are the library's (:func:`perfcap.body.actor.calibrate_actor`, :func:`perfcap.body.solve.solve`),
what the CLI runs.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from perfcap.anim.io import write_text_atomic
from perfcap.anim.skeleton import Skeleton
from perfcap.body import evaluate as E
from perfcap.body.actor import Actor, calibrate_actor
from perfcap.body.solve import SolveConfig, load_solver, solve
from perfcap.config import cpu_name, shared_path

# Varied whole-body motions; those that are held-out takes (validation or test) are left out at run time.
ROM = ("dataset-1_kick_normal_001", "dataset-1_punch_normal_001", "dataset-1_dance-short_normal_001",
       "dataset-1_bow_normal_001", "dataset-1_slash_normal_001", "dataset-1_punch_normal_002",
       "dataset-2_raise-up-both-hands_normal_002", "dataset-2_wave-both-hands_normal_003")


def joined(cases: list) -> tuple[np.ndarray, np.ndarray]:
    return np.concatenate([c.positions for c in cases]), np.concatenate([c.missing for c in cases])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", choices=["val", "test"], default="val")
    ap.add_argument("--actors", type=int, default=0, help="the first N actors only (0: all)")
    ap.add_argument("--decompose", action="store_true", help="also solve with true offsets / true bones swapped in")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--report", help="write the figures here (.json)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    loaded = load_solver()
    layout, cfg = loaded.layout, SolveConfig()
    held = set(E.held_out_take_names(None, None, "val")) | set(E.held_out_take_names(None, None, "test"))
    root = shared_path("data", "mocap", "bandai-namco")
    rom = [str(root / n.split("_")[0] / f"{n}.bvh.gz") for n in ROM if n not in held]
    plan, calibration = E.deal_actors(E.find_takes(E.held_out_take_names(None, None, a.split)), layout, 4, 0)
    groups: dict[int, list] = {}
    for p, z, s, g in plan:
        groups.setdefault(g, []).append((p, z, s))
    errs: dict[str, list] = {}
    offsets: dict[str, list] = {}
    rom_frames = 0
    for g, members in list(groups.items())[:a.actors or None]:
        z, s = members[0][1], members[0][2]
        case = lambda p: E.make_case(p, layout, "paper", 0, None, True, None, config=z, scale=s)  # noqa: E731
        cases = {p: case(p) for p, _, _ in members}
        cal = cases[calibration[g]]
        parts = [case(r) for r in rom]
        rom_frames = sum(len(c.positions) for c in parts)
        one = calibrate_actor(loaded, cal.positions, cal.missing, cal.rate_hz, cfg)
        rom_actor = calibrate_actor(loaded, *joined(parts), cal.rate_hz, cfg)
        used = layout.weights > 0
        for k, actor in (("one", one), ("rom", rom_actor)):
            offsets.setdefault(k, []).append(np.linalg.norm(actor.config - z, axis=-1)[used])
        fixed = {"one": one, "rom": rom_actor, "self": None}
        if a.decompose:
            idx = [cal.skeleton.names.index(n) for n in loaded.skeleton.names]
            true_skel = Skeleton(list(loaded.skeleton.names), loaded.skeleton.parents.copy(),
                                 cal.skeleton.offsets[idx].copy(), dict(loaded.skeleton.end_sites))
            fixed.update({"true offsets, calibrated bones": Actor(z, one.skeleton, rate_hz=cal.rate_hz),
                          "calibrated offsets, true bones": Actor(one.config, true_skel, rate_hz=cal.rate_hz),
                          "true offsets and bones": Actor(z, true_skel, rate_hz=cal.rate_hz)})
        for p, _, _ in members:
            if p == calibration[g]:
                continue
            c = cases[p]
            others = [cases[q] for q, _, _ in members if q != p]
            actors = {**fixed, "pool": calibrate_actor(loaded, *joined(others), c.rate_hz, cfg)}
            for k, actor in actors.items():
                sol = solve(loaded, c.positions, c.missing, c.rate_hz, cfg, actor=actor).solution
                errs.setdefault(k, []).append(E.compare(c, sol, layout)["position_mm"])
        print(f"actor {g}: " + ", ".join(f"{k} {np.concatenate(v).mean():.2f}" for k, v in errs.items()), flush=True)
    report = {"split": a.split, "actors": len(offsets["one"]), "takes": len(errs["one"]), "cpu": cpu_name(),
              "rom_takes": [r.rsplit("/", 1)[-1] for r in rom], "rom_frames": rom_frames,
              "position_mm": {k: E.error_stats(np.concatenate(v)) for k, v in errs.items()},
              "offsets_cm": {k: float(np.concatenate(v).mean()) for k, v in offsets.items()}}
    for k, v in report["position_mm"].items():
        print(f"{a.split}: calibrated on {k}: joint position mean {v['mean']:.2f} mm, p90 {v['p90']:.2f}")
    print("offsets from the truth (cm): " + ", ".join(f"{k} {v:.2f}" for k, v in report["offsets_cm"].items()))
    if a.report:
        write_text_atomic(a.report, json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
