"""``perfcap`` entry point: one sub-command group per stage.

Each stage module (``perfcap.cli.body``, ``perfcap.cli.speech``, ``perfcap.cli.face``) exposes
``register(subparsers)``, adding its group; every command sets ``func(args) -> int``. Every parser is a
:class:`perfcap.cli.common.Parser` (one help formatter: defaults shown). Exit status: 0 done, 1 done but a
check failed (``--check``, a failed take of a batch), 2 a user error (``perfcap: error: ...``), 130
interrupted.
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import os
import sys
import threading
from typing import NoReturn

from perfcap.cli.common import Parser
from perfcap.config import precision_override
from perfcap.errors import PerfcapError, no_such

STAGES = ("body", "face", "speech", "view")


def version() -> str:
    """The installed distribution's version, else the package's own."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("perfcap")
    except PackageNotFoundError:
        from perfcap import __version__

        return __version__


class _VersionAction(argparse.Action):
    """``--version``: prints ``perfcap X.Y.Z`` (looked up only when asked)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"perfcap {version()}")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="perfcap", description="Machine-learning performance capture.")
    parser.add_argument("--version", action=_VersionAction, help="print perfcap's version and exit")
    sub = parser.add_subparsers(dest="stage", metavar="{" + ",".join(STAGES + ("completion",)) + "}",
                                parser_class=Parser, help="the stage (or completion)")
    sub.required = True
    for stage in STAGES:
        try:
            mod = importlib.import_module(f"perfcap.cli.{stage}")
        except ModuleNotFoundError as e:
            if e.name == f"perfcap.cli.{stage}":
                continue  # stage not built yet
            raise
        mod.register(sub)
    p = sub.add_parser("completion", help="print a shell completion script: "
                                          "eval \"$(perfcap completion bash)\"")
    p.add_argument("shell", choices=["bash"], help="the shell")
    p.set_defaults(func=lambda a: print(bash_completion(build_parser()), end="") or 0)
    return parser


def walk(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """``(command path, parser)`` for the parser and every sub-command parser below it, depth first."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield from walk(child, path + (name,))


def bash_completion(parser: argparse.ArgumentParser) -> str:
    """A static bash completion script for the whole command tree (sub-commands, then each command's
    options; file names otherwise)."""
    cmds, opts = {}, {}
    for path, p in walk(parser):
        key = " ".join(("perfcap",) + path)  # bash: no empty key in an associative array
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        cmds[key] = " ".join(n for a in subs for n in a.choices)
        opts[key] = " ".join(s for a in p._actions if a.help != argparse.SUPPRESS for s in a.option_strings)
    lines = ["# perfcap bash completion: eval \"$(perfcap completion bash)\"",
             "declare -gA _perfcap_cmds=(" + " ".join(f'["{k}"]="{v}"' for k, v in cmds.items()) + ")",
             "declare -gA _perfcap_opts=(" + " ".join(f'["{k}"]="{v}"' for k, v in opts.items()) + ")",
             "_perfcap() {",
             '    local cur="${COMP_WORDS[COMP_CWORD]}" key=perfcap w i',
             "    for ((i = 1; i < COMP_CWORD; i++)); do",
             '        w="${COMP_WORDS[i]}"',
             '        [[ " ${_perfcap_cmds[$key]} " == *" $w "* ]] && key="$key $w"',
             "    done",
             '    if [[ "$cur" == -* ]]; then',
             '        COMPREPLY=($(compgen -W "${_perfcap_opts[$key]}" -- "$cur"))',
             '    elif [[ -n "${_perfcap_cmds[$key]}" ]]; then',
             '        COMPREPLY=($(compgen -W "${_perfcap_cmds[$key]}" -- "$cur"))',
             "    else",
             "        COMPREPLY=()",
             "    fi",
             "}",
             "complete -o default -F _perfcap perfcap",
             ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        precision_override()  # a bad PERFCAP_PRECISION is said before a command writes anything
        return int(args.func(args) or 0)
    except PerfcapError as e:
        print(f"perfcap: error: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:  # a reader that did not check: the same wording as the ones that do
        if e.filename is None:
            raise
        print(f"perfcap: error: {no_such(e.filename)}", file=sys.stderr)
        return 2
    except (PermissionError, IsADirectoryError, NotADirectoryError) as e:
        if e.filename is None:
            raise
        print(f"perfcap: error: {e.filename}: {e.strerror}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("perfcap: interrupted", file=sys.stderr)
        return 130


def run() -> NoReturn:
    """The console entry point: :func:`main`, then a quick exit. The interpreter's teardown took 0.45-0.7 s
    after `import torch` alone and 1.5-1.9 s after a 7,200-frame body solve, freeing what it held (AMD
    EPYC): the exit handlers run and the output is flushed, the teardown is skipped. With a thread still
    running that is not a daemon, the exit is the ordinary one, which waits for it."""
    rc = main()
    if any(t is not threading.main_thread() and not t.daemon for t in threading.enumerate()):
        sys.exit(rc)  # a thread the interpreter would wait for (daemon ones, as tqdm's monitor, it would not)
    atexit._run_exitfuncs()
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (BrokenPipeError, ValueError):  # the reader went away, or a stream was closed: nothing to flush
        pass
    os._exit(rc)


if __name__ == "__main__":
    run()
