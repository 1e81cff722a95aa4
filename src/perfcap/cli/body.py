"""``perfcap body ...``: argument parsing over ``perfcap.body``, nothing else.

Every command imports its library module only when it runs, so ``perfcap --help`` does not load torch.
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
from pathlib import Path

from perfcap.cli.common import (JSON, PLOT, VIDEO, add_fp32, add_max_frames, add_output, add_report, add_threads,
                                check_suffix, commands, positive, require_file, threads)
from perfcap.errors import PerfcapError, no_such

TAKE_SUFFIXES = (".c3d", ".trc", ".csv", ".npz")
BVH_SUFFIXES = (".bvh", ".bvh.gz")
SOLVED_SUFFIXES = BVH_SUFFIXES + (".glb", ".gltf", ".usd", ".usda", ".usdc", ".fbx")  # = body.solve.OUTPUT_SUFFIXES (no torch for --help)


def _paths(specs: list[str], suffixes: tuple[str, ...], what: str) -> list[str]:
    """Files from files, folders (every file below with one of ``suffixes``) or globs."""
    out: list[str] = []
    for s in specs:
        p = Path(s)
        if p.is_dir():
            out += sorted(str(q) for q in p.rglob("*") if q.is_file() and q.name.lower().endswith(suffixes))
        elif any(c in s for c in "*?["):
            out += sorted(glob.glob(s, recursive=True))
        elif p.exists():
            out.append(s)
        else:
            raise no_such(s, "file or folder")
    if not out:
        raise PerfcapError(f"no {what} ({', '.join(suffixes)}) found in {' '.join(specs)}")
    return out


def _bvh_paths(specs: list[str]) -> list[str]:
    return _paths(specs, (".bvh", ".bvh.gz"), "BVH files")


def _take_paths(specs: list[str]) -> list[str]:
    return _paths(specs, TAKE_SUFFIXES, "marker takes")


def _solve_config(args: argparse.Namespace):
    """The solve settings: the ``--config`` TOML file, then the flags that override it."""
    from dataclasses import replace

    from perfcap.body.solve import SolveConfig

    cfg = SolveConfig.load(args.config) if getattr(args, "config", None) else SolveConfig()
    over = {}
    if getattr(args, "no_calibrate", False):
        over["calibrate"] = False
    if getattr(args, "no_refine", False):
        over["refine"] = False
    if getattr(args, "fp32", False):
        over["precision"] = "fp32"
    return replace(cfg, **over)


def _threads(args: argparse.Namespace) -> None:
    """``--threads``, and malloc set to reuse the solve's freed tensors (:func:`perfcap.config.keep_freed_memory`)."""
    from perfcap.config import keep_freed_memory

    threads(args.threads)
    keep_freed_memory()


def _inputs(args: argparse.Namespace, *names: str) -> None:
    """The one missing-file error for each input file given (before any model is loaded); an argument may
    hold one file or a list of them."""
    for n in names:
        value = getattr(args, n, None)
        for path in value if isinstance(value, list) else [value] if value else []:
            require_file(path)


def _loaded(args: argparse.Namespace):
    """The model, with a ``--layout`` matched to it by marker names."""
    from perfcap.body.layout import read_layout
    from perfcap.body.solve import load_solver

    solver = load_solver(args.model)
    if getattr(args, "layout", None):
        solver.layout = read_layout(args.layout).matched_to(solver.layout, args.layout)
    return solver


# ---------------------------------------------------------------- commands

def cmd_prepare(args: argparse.Namespace) -> int:
    from perfcap.body.data import prepare_database
    from perfcap.config import shared_path

    check_suffix(args.output, (".npz",))
    specs = args.bvh or [str(shared_path("data", "mocap", "bandai-namco"))]
    paths = _bvh_paths(specs)
    out = prepare_database(paths, args.output)
    print(f"wrote {out} ({len(paths)} takes)")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from perfcap.body.train import TrainConfig, train

    require_file(args.config)
    train(TrainConfig.load(args.config), progress=not args.no_progress)
    return 0


def cmd_solve(args: argparse.Namespace) -> int:
    from perfcap.anim.io import check_output, write_text_atomic
    from perfcap.body.solve import solve

    _inputs(args, "take", "actor", "model", "layout", "config")
    check_suffix(args.output, SOLVED_SUFFIXES)
    if args.output.lower().endswith(".fbx"):
        from perfcap.anim.fbx import blender_python

        blender_python()  # missing Blender is said before the solve, not after
    if args.preview:
        check_suffix(args.preview, VIDEO)
    if args.report:
        check_suffix(args.report, JSON)
    check_output(args.output, [args.take])
    for extra in (args.preview, args.report):
        if extra:
            check_output(extra, [args.take, args.output])
    cfg = _solve_config(args)
    _threads(args)
    solver = _loaded(args)
    actor = None
    if args.actor:
        from perfcap.body.actor import read_actor

        actor = read_actor(args.actor, solver)
    from perfcap.body.c3d import take_frames

    # without a preview nothing needs the take whole: a C3D is streamed from disk, any length
    take, rate_hz = take_frames(args.take, solver.layout, args.up, whole=bool(args.preview))
    res = solve(solver, take, None, rate_hz, cfg, actor=actor, out=args.output, inputs=(args.take,),
                keep=bool(args.preview), progress=True)
    e = res.summary()["marker_error_mm"]
    worst = ", ".join(f"{n} {v:.0f}" for n, v in res.worst_markers())
    print(f"wrote {args.output}: {res.frames} frames at {rate_hz:g} Hz, {res.used * 100:.1f} % of marker "
          f"samples used; marker reconstruction error mean {e['mean']:.1f} mm, median {e['median']:.1f}, "
          f"p90 {e['p90']:.1f}; worst markers (mean mm) {worst}")
    if args.report:
        doc = {"take": str(args.take), "actor": args.actor, **res.summary()}
        write_text_atomic(args.report, json.dumps(doc, indent=1) + "\n", inputs=[args.take])
    if args.preview:
        from perfcap.body.preview import render_preview

        step = max(1, int(round(rate_hz / 30.0)))  # previews play at about 30 fps, in real time
        positions, missing = take.read(0, len(take))
        render_preview(res.skeleton, res.solution.global_pos[::step], None, positions[::step], missing[::step],
                       solver.layout.names, args.preview, fps=rate_hz / step, inputs=[args.take],
                       title=f"{Path(args.take).name}: observed markers over the solved skeleton")
        print(f"wrote {args.preview}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from perfcap.anim.io import check_output
    from perfcap.body.actor import calibrate_actor, write_actor

    _inputs(args, "takes", "model", "layout", "config")
    check_suffix(args.output, JSON)
    check_output(args.output, args.takes)
    cfg = _solve_config(args)
    _threads(args)
    solver = _loaded(args)
    from perfcap.body.c3d import join_takes, take_frames

    take, rate_hz = join_takes([take_frames(t, solver.layout, args.up) for t in args.takes], args.takes)
    actor = calibrate_actor(solver, take, None, rate_hz, cfg, source=", ".join(map(str, args.takes)))
    write_actor(args.output, actor, solver.layout.names, inputs=args.takes)
    import numpy as np

    moved = np.linalg.norm(actor.config - solver.layout.offsets, axis=-1)[solver.layout.weights > 0]
    print(f"wrote {args.output}: {len(solver.layout.names)} marker offsets (mean {moved.mean():.1f} cm from the "
          f"layout's, max {moved.max():.1f}) and {actor.skeleton.num_joints} bone offsets from {actor.frames} frames")
    return 0


def cmd_solve_batch(args: argparse.Namespace) -> int:
    from perfcap.body.batch import format_summary, solve_batch

    _inputs(args, "actor", "model", "layout", "config")
    takes = _take_paths(args.takes)
    cfg = _solve_config(args)
    outcomes = solve_batch(takes, args.output, model=args.model, actor=args.actor, cfg=cfg, layout=args.layout,
                           up=args.up, jobs=args.jobs, ray_address=args.ray,
                           log=lambda s: print(s, file=sys.stderr))
    print(format_summary(outcomes))
    print(f"wrote {Path(args.output) / 'summary.json'}")
    return 1 if any(o.status == "failed" for o in outcomes) else 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from perfcap.anim.io import write_text_atomic
    from perfcap.body import evaluate as E

    if bool(args.takes) == bool(args.split):
        raise PerfcapError("give --takes PATHS or --split val|test (one of them)")
    positive("--max-frames", args.max_frames, 3)
    _inputs(args, "model", "layout", "config", "database")
    if args.report:
        check_suffix(args.report, JSON)
    if args.plot:
        check_suffix(args.plot, PLOT)
    _threads(args)
    if args.takes:
        paths = _bvh_paths(args.takes)
    else:
        paths = E.find_takes(E.held_out_take_names(args.model, args.database, args.split))
    paths = E.pick_evenly(paths, args.max_takes)
    rep = E.evaluate_takes(paths, solver=args.solver, noise=args.noise, model_path=args.model, seed=args.seed,
                           max_frames=args.max_frames, layout_path=args.layout, proportions=args.proportions,
                           known_config=args.known_config, solve_config=_solve_config(args) if args.solver == "neural"
                           else None, actor_takes=args.actor_takes, log=lambda s: print(s, file=sys.stderr),
                           keep_errors=True)
    rep["split"] = args.split
    errors = rep.pop("_errors")
    if args.report:
        write_text_atomic(args.report, json.dumps(rep, indent=1) + "\n")
    if args.plot:
        E.plot_errors(errors["position_mm"], errors["orientation_deg"], args.plot,
                      f"{args.solver} solver, noise '{args.noise}', configuration {rep['configuration']}, "
                      f"{rep['num_takes']} takes, {rep['frames']} frames")
    print(E.format_report(rep))
    for out in (args.report, args.plot):
        if out:
            print(f"wrote {out}")
    return 0


def cmd_evaluate_gaps(args: argparse.Namespace) -> int:
    from perfcap.anim.io import write_text_atomic
    from perfcap.body.gapcheck import FILLS, evaluate_gaps, format_gaps

    positive("--max-frames", args.max_frames, 3)
    _inputs(args, "model", "layout", "config")
    if args.report:
        check_suffix(args.report, JSON)
    _threads(args)
    fills = FILLS
    if args.fills:
        from perfcap.body.gaps import FILLS as METHODS

        fills = []
        for spec in args.fills.split(","):
            method, _, sec = spec.partition(":")
            if method not in METHODS:
                raise PerfcapError(f"unknown gap fill {method!r}; choose from {', '.join(METHODS)} (as METHOD:SECONDS)")
            try:
                fills.append((method, float(sec) if sec else (0.0 if method == "none" else 0.1)))
            except ValueError:
                raise PerfcapError(f"--fills: {spec!r} is not METHOD:SECONDS") from None
    rep = evaluate_gaps(args.takes, fills, args.max_frames, _solve_config(args), args.seed, model=args.model,
                        layout=args.layout, log=lambda s: print(s, file=sys.stderr))
    if args.report:
        write_text_atomic(args.report, json.dumps(rep, indent=1) + "\n")
    print(format_gaps(rep))
    if args.report:
        print(f"wrote {args.report}")
    return 0


def cmd_layout_check(args: argparse.Namespace) -> int:
    from perfcap.body.layout_check import run_check

    _inputs(args, "layout")
    table, ok = run_check(args.layout, args.takes, args.num_takes, args.real, args.frame_step, args.tolerance)
    print(table)
    return 0 if ok else 1


def _lazy(module: str, func: str):
    def run(args: argparse.Namespace) -> int:
        import importlib

        return getattr(importlib.import_module(module), func)(args)
    return run


# ---------------------------------------------------------------- arguments

def _solve_args(p: argparse.ArgumentParser, layout: bool = True, threads: bool = True) -> None:
    p.add_argument("--model", help="solver model file (default: the shipped models/body/solver.pt)")
    if layout:
        p.add_argument("--layout", help="marker layout JSON with the model's markers, any order, matched by name "
                                        "(its offsets are the starting configuration; default: the model's)")
    p.add_argument("--up", choices=["x", "y", "z"], help="up axis of the take (default: from the file type)")
    p.add_argument("--config", help="solve settings, TOML (fields of perfcap.body.solve.SolveConfig; default: "
                                    "the defaults, docs/body.md)")
    p.add_argument("--no-refine", action="store_true",
                   help="skip the marker fit after the network (faster, less exact)")
    add_fp32(p)
    if threads:
        add_threads(p)


def register(sub: argparse._SubParsersAction) -> None:
    body = sub.add_parser("body", help="robust body solving from optical markers")
    bs = commands(body, "command")

    p = bs.add_parser("prepare", help="cache a BVH database into one array file for training")
    p.add_argument("bvh", nargs="*", help="BVH files, folders or globs (default: the Bandai data in ../shared)")
    add_output(p, "database cache to write (.npz)", default="cache/bandai.npz")
    p.set_defaults(func=cmd_prepare)

    p = bs.add_parser("train", help="train the solver network")
    p.add_argument("--config", required=True, help="TOML training config (configs/body_default.toml)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = bs.add_parser("solve", help="solve a marker take (C3D, TRC, CSV, npz) to a BVH")
    p.add_argument("take", help="marker take: .c3d, .trc, .csv or .npz")
    add_output(p, "the solved take, by suffix: .bvh (.bvh.gz gzipped), glTF (.glb, .gltf), USD (.usda, .usdc, .usd), "
                  ".fbx (through Blender)", required=True)
    p.add_argument("--actor", help="actor profile from 'perfcap body calibrate' (default: calibrate on this take)")
    p.add_argument("--no-calibrate", action="store_true",
                   help="use the layout's mean marker offsets instead of calibrating on the take")
    _solve_args(p)
    p.add_argument("--preview", help="also render the observed markers over the solved skeleton (.mp4 or .gif)")
    add_report(p, "also write a JSON report (marker reconstruction error, samples used, settings) here (.json)")
    p.set_defaults(func=cmd_solve)

    p = bs.add_parser("calibrate", help="measure an actor's marker offsets and bone lengths on one or more takes")
    p.add_argument("takes", nargs="+", metavar="take",
                   help="takes of the actor, one rate (a range-of-motion take is best; several are calibrated "
                        "on together): .c3d, .trc, .csv or .npz")
    add_output(p, "actor profile to write (.json)", required=True)
    _solve_args(p)
    p.set_defaults(func=cmd_calibrate)

    p = bs.add_parser("solve-batch", help="solve many takes into a folder (resumable; local jobs or Ray)")
    p.add_argument("takes", nargs="+", help="marker takes: files, folders or globs")
    add_output(p, "output folder: NAME.bvh and NAME.json per take, summary.json", required=True, metavar="FOLDER")
    p.add_argument("--actor", help="actor profile for every take (default: calibrate on each take)")
    p.add_argument("--no-calibrate", action="store_true", help="use the layout's mean marker offsets")
    p.add_argument("--jobs", type=int, default=1, help="worker processes on this machine (each gets cores / jobs "
                                                       "torch threads)")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="run the takes as tasks on this Ray cluster ('local': start one on this machine; "
                        "default: local worker processes)")
    _solve_args(p, threads=False)  # each worker takes cores / jobs threads
    p.set_defaults(func=cmd_solve_batch)

    p = bs.add_parser("evaluate", help="evaluate a solver on held-out takes with synthetic noise")
    p.add_argument("--takes", nargs="+", metavar="PATH", help="BVH takes: files, folders or globs (or --split)")
    p.add_argument("--split", choices=["val", "test"],
                   help="the model's held-out takes: val (what choices were made on) or test (reported)")
    p.add_argument("--max-takes", type=int, help="at most this many takes, spread evenly over the list "
                                                 "(default: all)")
    p.add_argument("--database", help="database cache for --split (default: the model's training database)")
    p.add_argument("--noise", choices=["none", "paper", "jitter", "gaps", "swaps", "all"], default="paper",
                   help="marker corruption (docs/body-evaluate.md)")
    p.add_argument("--solver", choices=["neural", "baseline"], default="neural", help="which solver")
    p.add_argument("--known-config", action="store_true",
                   help="hand the solver the true marker configuration (an oracle figure; default: the solver "
                        "finds it, as for a user)")
    p.add_argument("--actor-takes", type=int, default=0, metavar="N",
                   help="deal the takes to actors of N takes; calibrate each on its longest, solve the rest with "
                        "it (0: no actors)")
    p.add_argument("--seed", type=int, default=0, help="corruption and configuration seed")
    add_max_frames(p, "solve only the first N frames of each take (default: all)")
    p.add_argument("--proportions", action="store_true", help="also sample actor proportions per take")
    p.add_argument("--layout", help="marker layout JSON for the baseline (default: the model's; the neural solver "
                                    "always uses its model's)")
    _solve_args(p, layout=False)
    add_report(p)
    p.add_argument("--plot", help="also write the error histograms here (.png, .pdf, .svg)")
    p.set_defaults(func=cmd_evaluate)

    p = bs.add_parser("evaluate-gaps", help="how far real occlusion patterns move the joints of complete real takes, "
                                            "per gap filling")
    p.add_argument("--takes", nargs="+", help="complete real takes (default: CMU 85_02 and HDM05 in ../shared)")
    p.add_argument("--fills", help="comma-separated METHOD:SECONDS, METHOD one of none, linear, spline, rigid "
                                   "(default: none, linear:0.1, linear:1, spline:1, rigid:2)")
    add_max_frames(p, "frames of each take", default=1200)
    p.add_argument("--seed", type=int, default=0, help="gap pattern seed")
    _solve_args(p)
    add_report(p)
    p.set_defaults(func=cmd_evaluate_gaps)

    p = bs.add_parser("layout-check", help="compare layout marker distances with real captures")
    p.add_argument("--layout", help="layout JSON (default: the built-in 41-marker CMU/HDM05 layout)")
    p.add_argument("--takes", nargs="+", help="BVH takes to synthesize on (default: 30 Bandai takes in ../shared)")
    p.add_argument("--num-takes", type=int, default=30, help="how many default takes")
    p.add_argument("--real", nargs="+", help="labelled real captures (default: 85_02 and HDM_mm_01-02_03_120)")
    p.add_argument("--frame-step", type=int, default=2, help="use every N-th BVH frame")
    p.add_argument("--tolerance", type=float, default=0.10, help="relative bar")
    p.set_defaults(func=cmd_layout_check)

    p = bs.add_parser("preview", help="render skeleton, clean and corrupted markers to a video")
    p.add_argument("take", help="a BVH take (.bvh or .bvh.gz)")
    add_output(p, "preview video, .mp4 or .gif", required=True)
    p.add_argument("--layout", help="marker layout JSON (default: the 41-marker CMU/HDM05 set)")
    p.add_argument("--noise", choices=["none", "paper", "jitter", "gaps", "swaps", "all"], default="paper",
                   help="marker corruption")
    p.add_argument("--names", action="store_true", help="draw marker names")
    add_max_frames(p, "only the first N frames (default: all)")
    p.add_argument("--seed", type=int, default=0, help="corruption seed")
    p.set_defaults(func=_lazy("perfcap.cli.body_preview", "run"))

    p = bs.add_parser("demo", help="synthesize, corrupt and preview a built-in take, then solve it (no ../shared)")
    add_output(p, "output folder", default="out/demo", metavar="FOLDER")
    p.add_argument("--noise", choices=["none", "paper", "jitter", "gaps", "swaps", "all"], default="paper",
                   help="marker corruption")
    p.add_argument("--seed", type=int, default=0, help="seed")
    p.add_argument("--model", help="solver model (default: the shipped model)")
    p.set_defaults(func=_lazy("perfcap.cli.body_preview", "run_demo"))
