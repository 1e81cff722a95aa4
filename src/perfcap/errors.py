"""The one exception type for user errors, and the one wording of the common ones.

The CLI prints a :class:`PerfcapError` as ``perfcap: error: MESSAGE`` and exits 2. The common errors are
worded here, once, and every command and writer raises them through these functions:

- a missing input: ``PATH: no such file`` (``... no such folder``, ``... no such file or folder``), with an
  optional hint in parentheses: :func:`no_such`, :func:`require_file`, :func:`require_folder`,
  :func:`require_path`;
- an output whose suffix picks no writer: ``PATH: unknown output suffix '.xyz' (known: .a, .b)``:
  :func:`check_suffix`, :func:`unknown_suffix`;
- an output that cannot be written: ``cannot write PATH: REASON`` (a full disk, a read-only folder, a
  missing permission): :func:`cannot_write`.

Nothing here imports more than the standard library (``perfcap --help`` stays fast).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable


class PerfcapError(Exception):
    """A user-facing error (bad input file, unknown name, ...). Message says the file and the place."""


def _hint(hint: str) -> str:
    return f" ({hint})" if hint else ""


def no_such(path: str | os.PathLike, kind: str = "file", hint: str = "") -> PerfcapError:
    """The error for a missing input: ``PATH: no such file`` (``kind``: ``file``, ``folder`` or ``file or
    folder``), ``hint`` in parentheses after it."""
    return PerfcapError(f"{path}: no such {kind}{_hint(hint)}")


def require_file(path: str | os.PathLike, hint: str = "") -> Path:
    """``path`` as a :class:`Path` when it is a file; else the one missing-file error."""
    p = Path(path)
    if p.is_file():
        return p
    if p.is_dir():
        raise PerfcapError(f"{p}: is a folder, not a file{_hint(hint)}")
    raise no_such(p, "file", hint)


def require_folder(path: str | os.PathLike, hint: str = "") -> Path:
    """``path`` as a :class:`Path` when it is a folder; else the one missing-folder error."""
    p = Path(path)
    if p.is_dir():
        return p
    if p.exists():
        raise PerfcapError(f"{p}: is a file, not a folder{_hint(hint)}")
    raise no_such(p, "folder", hint)


def require_path(path: str | os.PathLike, hint: str = "") -> Path:
    """``path`` as a :class:`Path` when it exists (a file or a folder); else the one missing-path error."""
    p = Path(path)
    if p.exists():
        return p
    raise no_such(p, "file or folder", hint)


def unknown_suffix(path: str | os.PathLike, known: Iterable[str], hint: str = "") -> PerfcapError:
    """The error for an output suffix no writer takes: the path, its suffix and the known ones."""
    suffix = Path(path).suffix or "(none)"
    extra = f"; {hint}" if hint else ""
    return PerfcapError(f"{path}: unknown output suffix {suffix!r} (known: {', '.join(known)}{extra})")


def check_suffix(path: str | os.PathLike, known: Iterable[str], hint: str = "") -> str:
    """The one of ``known`` (``.bvh``, ``.bvh.gz``, ...; case-insensitive, longest first) that ``path`` ends
    in; else :func:`unknown_suffix` is raised."""
    known = tuple(known)
    name = Path(path).name.lower()
    for k in sorted(known, key=len, reverse=True):
        if name.endswith(k.lower()) and len(name) > len(k):
            return k
    raise unknown_suffix(path, known, hint)


def cannot_write(path: str | os.PathLike, reason: str) -> PerfcapError:
    """The error for an output that cannot be written: ``cannot write PATH: REASON``."""
    return PerfcapError(f"cannot write {path}: {reason}")
