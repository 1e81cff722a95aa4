"""Which marker offsets cost the joints of a user's solve? (Figures of the body card, 2026-12-17.)

``.venv/bin/python scripts/body_config_diagnosis.py [--train-takes 300]``, on the validation split only:

1. On training takes, the offset changes from the layout mean that a solve measures (no shrink, no clamp)
   against the sampled ones; per offset and axis of its joint's frame the least-squares gain of one on the
   other (clipped 0-1.5). Gain >= 0.5: a direction the take pins down.
2. On the validation takes, the offsets measured as a solve measures them but from the true poses.
3. On the validation takes, each solved four times with a configuration given: the solve's own estimate
   (shrink 0.25), the truth in the directions a take does not pin down, the truth in those it does, and
   the truth everywhere.
"""

from __future__ import annotations

import argparse

import numpy as np

from perfcap.body.evaluate import compare, error_stats, find_takes, held_out_take_names, make_case, pick_evenly
from perfcap.body.solve import SolveConfig, _check_take, calibrate_config, load_solver, plan_take, solve
from perfcap.config import shared_path


def cases_of(loaded, paths: list[str]) -> list:
    """The evaluation's synthetic takes (:func:`perfcap.body.evaluate.make_case`), paper noise, seed 0."""
    return [make_case(p, loaded.layout, "paper", 0) for p in paths]


def offset_changes(loaded, cases: list, cfg: SolveConfig) -> np.ndarray:
    """The offset changes from the layout mean ``[takes, M, K, 3]`` cm that a solve with ``cfg`` finds."""
    return np.asarray([plan_take(loaded, _check_take(loaded, c.positions, c.missing), c.rate_hz, cfg).config
                       - loaded.layout.offsets for c in cases])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train-takes", type=int, default=300)
    a = ap.parse_args()
    loaded = load_solver(None)
    lay = loaded.layout
    val, test = held_out_take_names(split="val"), held_out_take_names(split="test")
    root = shared_path("data", "mocap", "bandai-namco")
    names = sorted({p.name.split(".")[0] for p in root.rglob("*.bvh*") if p.name.endswith((".bvh", ".bvh.gz"))})
    train = pick_evenly([n for n in names if n not in set(val) | set(test)], a.train_takes)
    raw = SolveConfig(calibrate_shrink=0.0, calibrate_max_cm=1e6)  # what the take measures, unshrunk
    cases = cases_of(loaded, find_takes(train, root))
    e_tr, t_tr = offset_changes(loaded, cases, raw), np.asarray([c.config - lay.offsets for c in cases])
    gain = np.clip((e_tr * t_tr).sum(0) / ((e_tr ** 2).sum(0) + 1e-9), 0.0, 1.5)
    used = np.broadcast_to((lay.weights > 0)[..., None], gain.shape)
    pinned = (gain >= 0.5) & used
    paths = find_takes(sorted(val), root)
    cases = cases_of(loaded, paths)
    e_v, t_v = offset_changes(loaded, cases, raw), np.asarray([c.config - lay.offsets for c in cases])
    found = offset_changes(loaded, cases, SolveConfig())  # the solve's own (shrink 0.25, clamped at 6 cm)
    rms = lambda x, m: float(np.sqrt((x[:, m] ** 2).mean()))  # noqa: E731
    print(f"{len(train)} training takes, {len(paths)} validation takes; {int(pinned.sum())} of {int(used.sum())} "
          f"offset directions pinned down (gain >= 0.5)")
    print(f"validation offsets, rms per axis: pinned {rms(found - t_v, pinned):.2f} cm (truth's spread "
          f"{rms(t_v, pinned):.2f}), not pinned {rms(found - t_v, used & ~pinned):.2f} cm "
          f"(with the gains {rms(gain * e_v - t_v, used & ~pinned):.2f}; spread {rms(t_v, used & ~pinned):.2f})")
    from_truth = [calibrate_config(lay, c.global_rot, c.global_pos, np.nan_to_num(c.positions), ~c.missing, 0.0, 1e6)
                  - lay.offsets for c in cases]
    print(f"offsets measured from the true poses, rms per axis: pinned "
          f"{rms(np.asarray(from_truth) - t_v, pinned):.2f} cm")
    rows = {"the solve's own estimate (shrink 0.25)": lambda i: found[i],
            "truth where a take does not pin down": lambda i: np.where(pinned, found[i], t_v[i]),
            "truth where a take pins down": lambda i: np.where(pinned, t_v[i], found[i]),
            "truth everywhere (oracle)": lambda i: t_v[i]}
    for name, make in rows.items():
        pos, rot = [], []
        for i, case in enumerate(cases):
            sol = solve(loaded, case.positions, case.missing, case.rate_hz, config=lay.offsets + make(i)).solution
            e = compare(case, sol, lay)
            pos.append(e["position_mm"].ravel())
            rot.append(e["orientation_deg"].ravel())
        ps, rs = error_stats(np.concatenate(pos)), error_stats(np.concatenate(rot))
        print(f"{name}: position {ps['mean']:.2f} / p90 {ps['p90']:.2f} / p99.99 {ps['p99_99']:.1f} mm, "
              f"orientation {rs['mean']:.2f} / p90 {rs['p90']:.2f} deg")


if __name__ == "__main__":
    main()
