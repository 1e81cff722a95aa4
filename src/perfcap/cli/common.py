"""What every ``perfcap`` command shares: the parser and help formatter, and the conventional options.

The convention (README "Command-line convention"): ``-o/--output`` for a command's main output (a file or a
folder), ``--report`` for a JSON report, ``--plot`` for a plot, ``--fp32`` to force float32 where a network
would run in bfloat16, ``--max-frames`` for a frame limit, ``--threads`` (default: this machine's cores),
``--no-augment``; help on every option with its default shown; outputs of an unknown suffix refused with
the known ones (:func:`perfcap.errors.check_suffix`); missing inputs worded once
(:func:`perfcap.errors.require_file`). Standard library only: ``perfcap --help`` imports no torch.
"""

from __future__ import annotations

import argparse
import os

from perfcap.errors import PerfcapError, check_suffix, require_file, require_folder, require_path

__all__ = ["BF16_UNITS", "HelpFormatter", "Parser", "commands", "add_output", "add_report", "add_threads", "add_fp32",
           "add_max_frames", "hidden", "use_bf16", "threads", "positive", "check_suffix", "require_file",
           "require_folder", "require_path", "JSON", "VIDEO", "PLOT"]

JSON = (".json",)
VIDEO = (".mp4", ".gif")
PLOT = (".png", ".pdf", ".svg")


class HelpFormatter(argparse.HelpFormatter):
    """Shows each option's default after its help, ``(default: X)``, unless the help already says it (an
    option whose default is ``None`` or a switch's ``False`` says in words what happens without it)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        h = action.help or ""
        if "%(default)" in h or "(default" in h or action.required:
            return h
        if action.default is None or action.default is False or action.default is argparse.SUPPRESS:
            return h
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return h + " (default: %(default)s)"
        return h


class Parser(argparse.ArgumentParser):
    """Every ``perfcap`` parser: :class:`HelpFormatter`; sub-command parsers made from it are Parsers too."""

    def __init__(self, *args, formatter_class=HelpFormatter, **kwargs):
        super().__init__(*args, formatter_class=formatter_class, **kwargs)


def commands(parser: argparse.ArgumentParser, dest: str) -> argparse._SubParsersAction:
    """The required sub-command group of a stage."""
    sub = parser.add_subparsers(dest=dest, metavar="COMMAND", help="the command (one of those below)")
    sub.required = True
    return sub


def add_output(p: argparse.ArgumentParser, help: str, **kw) -> argparse.Action:
    """``-o/--output``: the command's main output (a file, or a folder). The old ``--out`` still works as
    argparse's abbreviation of ``--output``."""
    return p.add_argument("-o", "--output", help=help, **kw)


def add_report(p: argparse.ArgumentParser, help: str = "also write the JSON report here (.json)") -> argparse.Action:
    return p.add_argument("--report", metavar="JSON", help=help)


def add_threads(p: argparse.ArgumentParser) -> argparse.Action:
    return p.add_argument("--threads", type=int, default=os.cpu_count() or 1,
                          help="torch threads (default: this machine's cores, %(default)s)")


BF16_UNITS = "where the CPU has bf16 units (AMX or AVX-512 BF16)"  # the precision rule, in every --fp32 help


def add_fp32(p: argparse.ArgumentParser, help: str = f"run the network in float32 (default: bfloat16 {BF16_UNITS}, "
                                                     "else float32)") -> argparse.Action:
    return p.add_argument("--fp32", action="store_true", help=help)


def add_max_frames(p: argparse.ArgumentParser, help: str = "process at most this many frames (default: all)",
                   **kw) -> argparse.Action:
    return p.add_argument("--max-frames", type=int, metavar="N", help=help, **kw)


def hidden(p: argparse.ArgumentParser, *flags: str, **kw) -> argparse.Action:
    """An old spelling kept working, absent from help and usage."""
    return p.add_argument(*flags, help=argparse.SUPPRESS, **kw)


def use_bf16(fp32: bool) -> bool:
    """The precision convention: bfloat16 where the CPU runs it fast (:func:`perfcap.config.cpu_has_fast_bf16`,
    ``PERFCAP_PRECISION`` overrides), unless ``--fp32``."""
    from perfcap.config import cpu_has_fast_bf16

    return not fp32 and cpu_has_fast_bf16()


def threads(n: int) -> None:
    """Set torch's thread count (``--threads``)."""
    import torch

    torch.set_num_threads(max(1, n))


def positive(name: str, value: int | None, minimum: int = 1) -> None:
    if value is not None and value < minimum:
        raise PerfcapError(f"{name} must be at least {minimum} (got {value})")
