"""File helpers: atomic writes that never replace an input file."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator, Iterable

from perfcap.errors import PerfcapError


def check_output(out: str | os.PathLike, inputs: Iterable[str | os.PathLike] = ()) -> Path:
    """Refuse an output path that is one of the inputs; create its parent folder."""
    out_p = Path(out)
    for inp in inputs:
        ip = Path(inp)
        if ip.exists() and out_p.exists() and os.path.samefile(ip, out_p):
            raise PerfcapError(f"refusing to write over the input file {ip}")
        if ip.resolve() == out_p.resolve():
            raise PerfcapError(f"refusing to write over the input file {ip}")
    out_p.parent.mkdir(parents=True, exist_ok=True)
    return out_p


@contextlib.contextmanager
def atomic_path(out: str | os.PathLike, inputs: Iterable[str | os.PathLike] = ()) -> Iterator[Path]:
    """Yield a temporary path beside ``out``; on success it is renamed onto ``out`` in one step.

    The temporary name keeps the suffix of ``out`` so writers that pick a format by suffix work.
    """
    out_p = check_output(out, inputs)
    fd, tmp = tempfile.mkstemp(prefix=f".{out_p.stem}.", suffix="".join(out_p.suffixes) or ".tmp", dir=out_p.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual permissions
    tmp_p = Path(tmp)
    try:
        yield tmp_p
        os.replace(tmp_p, out_p)
    finally:
        if tmp_p.exists():
            tmp_p.unlink()


def write_text_atomic(out: str | os.PathLike, text: str, inputs: Iterable[str | os.PathLike] = ()) -> Path:
    with atomic_path(out, inputs) as tmp:
        tmp.write_text(text)
    return Path(out)


def write_bytes_atomic(out: str | os.PathLike, data: bytes, inputs: Iterable[str | os.PathLike] = ()) -> Path:
    with atomic_path(out, inputs) as tmp:
        tmp.write_bytes(data)
    return Path(out)
