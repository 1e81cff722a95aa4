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


def read_document(path: str | os.PathLike, what: str, kind: str | None = None) -> dict:
    """A JSON or TOML file as a dict (``kind`` ``"json"`` or ``"toml"``; default: JSON for ``.json``,
    else TOML); a missing file, bad text or a document that is not a table is one clear error naming
    ``what`` the file should have been."""
    import json
    import tomllib

    p = Path(path)
    try:
        text = p.read_text()
        kind = kind or ("json" if p.suffix.lower() == ".json" else "toml")
        doc = json.loads(text) if kind == "json" else tomllib.loads(text)
    except FileNotFoundError:
        raise PerfcapError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise PerfcapError(f"{p}: is a folder, not {what}") from None
    except (ValueError, UnicodeDecodeError) as e:  # JSONDecodeError and TOMLDecodeError are ValueErrors
        raise PerfcapError(f"{p}: not {what} ({e})") from None
    if not isinstance(doc, dict):
        raise PerfcapError(f"{p}: not {what} (not a table of keys)")
    return doc


def settings_from(cls, doc: dict, source: str):
    """A settings dataclass ``cls`` from a document: unknown keys and values of the wrong type are
    refused (an int stands for a float; a bool is no number)."""
    from dataclasses import fields

    known = {f.name for f in fields(cls)}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise PerfcapError(f"{source}: unknown settings {', '.join(unknown)} (known: {', '.join(sorted(known))})")
    default = cls()
    out = {}
    for k, v in doc.items():
        want = type(getattr(default, k))
        ok = isinstance(v, want) and not (want in (int, float) and isinstance(v, bool))
        if want is float and isinstance(v, int) and not isinstance(v, bool):
            ok, v = True, float(v)
        if not ok:
            raise PerfcapError(f"{source}: {k} must be {want.__name__}, got {v!r}")
        out[k] = v
    return cls(**out)
