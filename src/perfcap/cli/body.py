"""``perfcap body ...``: thin argument parsing over ``perfcap.body``."""

from __future__ import annotations

import argparse
import glob
import importlib
from pathlib import Path

from perfcap.errors import PerfcapError


def _bvh_paths(specs: list[str]) -> list[str]:
    out: list[str] = []
    for s in specs:
        p = Path(s)
        if p.is_dir():
            out += sorted(glob.glob(str(p / "**" / "*.bvh"), recursive=True) +
                          glob.glob(str(p / "**" / "*.bvh.gz"), recursive=True))
        elif any(c in s for c in "*?["):
            out += sorted(glob.glob(s, recursive=True))
        elif p.exists():
            out.append(s)
        else:
            raise PerfcapError(f"{s}: no such file or folder")
    if not out:
        raise PerfcapError(f"no BVH files found in {' '.join(specs)}")
    return out


def cmd_prepare(args: argparse.Namespace) -> int:
    from perfcap.body.data import prepare_database
    from perfcap.config import shared_path

    specs = args.bvh or [str(shared_path("data", "mocap", "bandai-namco"))]
    paths = _bvh_paths(specs)
    out = prepare_database(paths, args.output)
    print(f"wrote {out} ({len(paths)} takes)")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from perfcap.body.train import TrainConfig, train

    train(TrainConfig.load(args.config), progress=not args.no_progress)
    return 0


def _lazy(module: str, func: str):
    def run(args: argparse.Namespace) -> int:
        return getattr(importlib.import_module(module), func)(args)
    return run


def register(sub: argparse._SubParsersAction) -> None:
    body = sub.add_parser("body", help="robust body solving from optical markers")
    bs = body.add_subparsers(dest="command", metavar="COMMAND")
    bs.required = True

    p = bs.add_parser("prepare", help="cache a BVH database into one array file for training")
    p.add_argument("bvh", nargs="*", help="BVH files, folders or globs (default: the Bandai data in ../shared)")
    p.add_argument("-o", "--output", default="cache/bandai.npz")
    p.set_defaults(func=cmd_prepare)

    p = bs.add_parser("train", help="train the solver network")
    p.add_argument("--config", required=True, help="TOML training config")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_train)

    for name, module, help_ in (
        ("layout-check", "perfcap.body.layout_check", "compare layout marker distances with real captures"),
        ("preview", "perfcap.cli.body_preview", "render skeleton, clean and corrupted markers to a video"),
        ("demo", "perfcap.cli.body_preview", "synthesize, corrupt and preview a built-in take (no ../shared)"),
        ("solve", "perfcap.body.solve", "solve a marker take (C3D, TRC, CSV, npz) to a BVH"),
        ("evaluate", "perfcap.body.evaluate", "evaluate a solver on held-out takes with synthetic noise"),
    ):
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name == module:
                continue  # not built yet
            raise
        p = bs.add_parser(name, help=help_)
        adder = getattr(mod, "add_arguments" if name != "demo" else "add_demo_arguments")
        adder(p)
        p.set_defaults(func=getattr(mod, "run" if name != "demo" else "run_demo"))
