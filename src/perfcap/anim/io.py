"""File helpers: atomic writes that never replace an input file."""

from __future__ import annotations

import contextlib
import errno
import glob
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
    try:
        out_p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise PerfcapError(f"cannot write {out_p}: {e.strerror or e}") from None
    return out_p


# a write that fails for one of these is the user's to fix (disk, permissions), said in one line
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG, errno.EIO}
PARTIAL = ".partial"  # the suffix of a file being written; it is renamed onto its name when complete


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale_partials(out: Path) -> list[Path]:
    """Delete the partial files a killed writer of ``out`` left (their writer's pid is dead)."""
    gone = []
    for q in out.parent.glob(glob.escape(f".{out.name}.") + f"*{PARTIAL}*"):
        try:
            pid = int(q.name[len(out.name) + 2:].split(".", 1)[0])
        except ValueError:
            continue
        if pid != os.getpid() and not _pid_alive(pid):
            q.unlink(missing_ok=True)
            gone.append(q)
    return gone


@contextlib.contextmanager
def atomic_path(out: str | os.PathLike, inputs: Iterable[str | os.PathLike] = ()) -> Iterator[Path]:
    """Yield a temporary path beside ``out``; on success it is renamed onto ``out`` in one step.

    So a writer killed at any point (even by ``kill -9``) leaves the last complete ``out`` or none, never
    half of one. The temporary is ``.NAME.PID.XXXX.partial`` + the suffixes of ``out`` (writers that pick a
    format by suffix work); one a killed process left is removed by the next write of the same ``out``.
    A full disk, a read-only folder or a missing permission is one :class:`PerfcapError` naming ``out``.
    """
    out_p = check_output(out, inputs)
    remove_stale_partials(out_p)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{out_p.name}.{os.getpid()}.",
                                   suffix=PARTIAL + "".join(out_p.suffixes), dir=out_p.parent)
    except OSError as e:
        raise PerfcapError(f"cannot write {out_p}: {e.strerror or e}") from None
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual permissions
    tmp_p = Path(tmp)
    try:
        yield tmp_p
        os.replace(tmp_p, out_p)
    except OSError as e:
        if e.errno in _WRITE_ERRNOS:
            raise PerfcapError(f"cannot write {out_p}: {e.strerror}") from None
        raise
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
        raise PerfcapError(f"{p}: not {what} ({str(e)[:200]})") from None
    except RecursionError:  # arrays nested thousands deep
        raise PerfcapError(f"{p}: not {what} (nested too deeply)") from None
    if not isinstance(doc, dict):
        raise PerfcapError(f"{p}: not {what} (not a table of keys)")
    return doc


def settings_from(cls, doc: dict, source: str):
    """A settings dataclass ``cls`` from a document: unknown keys and values of the wrong type are
    refused (an int stands for a float; a bool is no number; ``nan`` and ``inf``, which TOML allows,
    are no setting)."""
    import math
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
            ok, v = abs(v) < 1e300, float(v) if abs(v) < 1e300 else v
        if ok and want is float and not math.isfinite(v):
            raise PerfcapError(f"{source}: {k} must be a finite number, got {v!r}")
        if not ok:
            raise PerfcapError(f"{source}: {k} must be {want.__name__}, got {str(v)[:80]!r}")
        out[k] = v
    return cls(**out)


def read_text(path: str | os.PathLike, what: str) -> str:
    """A text file's contents (``.gz`` decompressed); a missing file, a folder or corrupt gzip data is one
    clear error naming ``what`` the file should have been. UTF-8, else Latin-1: capture software on
    Windows writes marker and joint names in the local code page, and such a file should still read."""
    import gzip
    import zlib

    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise PerfcapError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise PerfcapError(f"{p}: is a folder, not {what}") from None
    except OSError as e:
        raise PerfcapError(f"{p}: cannot read ({e.strerror})") from None
    if raw[:2] == b"\x1f\x8b" or p.name.lower().endswith(".gz"):
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError, zlib.error) as e:  # BadGzipFile is an OSError
            raise PerfcapError(f"{p}: truncated or corrupt gzip data ({e})") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


def read_npz(path: str | os.PathLike, what: str) -> dict:
    """The arrays of an ``.npz`` file as ``{name: ndarray}``; every way a damaged one fails (not a zip,
    bad CRC, a truncated member, pickled objects) is one clear error naming ``what`` it should have been.

    Each member's ``.npy`` header is checked against the member's size before its array is allocated:
    a header saying ``(1000000000000,)`` for a few bytes of data is refused, not tried.
    """
    import math
    import tokenize
    import zipfile
    import zlib

    import numpy as np

    p = Path(path)
    if not p.exists():
        raise PerfcapError(f"{p}: no such file")
    if p.is_dir():
        raise PerfcapError(f"{p}: is a folder, not {what}")
    fmt = np.lib.format
    out = {}
    try:
        with zipfile.ZipFile(p) as z:
            for info in z.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                name = info.filename[:-4]
                # deflate expands at most ~1032 times: a larger claim is a damaged directory entry
                if info.file_size > 1100 * info.compress_size + 4096:
                    raise ValueError(f"{name}: member claims {info.file_size} bytes from {info.compress_size}")
                with z.open(info) as f:
                    version = fmt.read_magic(f)
                    if version == (1, 0):
                        shape, fortran, dtype = fmt.read_array_header_1_0(f)
                    elif version == (2, 0):
                        shape, fortran, dtype = fmt.read_array_header_2_0(f)
                    else:
                        raise ValueError(f"{name}: unsupported .npy version {version}")
                    if dtype.hasobject:
                        raise ValueError(f"{name}: holds Python objects, which loading would unpickle")
                    if any(n < 0 for n in shape):
                        raise ValueError(f"{name}: negative shape {shape}")
                    size = math.prod(shape) * dtype.itemsize
                    if size > info.file_size:
                        raise ValueError(f"{name}: header says {shape} of {dtype} ({size} bytes), the file holds "
                                         f"{info.file_size}")
                    data = f.read(size)
                if len(data) < size:
                    raise ValueError(f"{name}: truncated data")
                a = np.frombuffer(data, dtype=dtype, count=math.prod(shape)) if size else np.zeros(shape, dtype)
                out[name] = (a.reshape(shape[::-1]).T if fortran else a.reshape(shape)).copy()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, OSError, EOFError, ValueError, TypeError,
            NotImplementedError, RuntimeError, SyntaxError, tokenize.TokenError) as e:
        # RuntimeError: an encrypted member; NotImplementedError: an unknown compression method;
        # SyntaxError/TokenError: a damaged .npy header dictionary
        raise PerfcapError(f"{p}: not {what} ({type(e).__name__}: {str(e)[:200]})") from None
    return out
