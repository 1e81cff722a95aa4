"""``perfcap`` entry point: one sub-command group per stage.

Each stage module (``perfcap.cli.body``, ``perfcap.cli.speech``, ``perfcap.cli.face``) exposes
``register(subparsers)``, adding its group; every command sets ``func(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from perfcap.errors import PerfcapError

STAGES = ("body", "face", "speech")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="perfcap", description="Machine-learning performance capture.")
    sub = parser.add_subparsers(dest="stage", metavar="{" + ",".join(STAGES) + "}")
    sub.required = True
    for stage in STAGES:
        try:
            mod = importlib.import_module(f"perfcap.cli.{stage}")
        except ModuleNotFoundError as e:
            if e.name == f"perfcap.cli.{stage}":
                continue  # stage not built yet
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except PerfcapError as e:
        print(f"perfcap: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("perfcap: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
