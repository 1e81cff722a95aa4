"""Fuzz targets for every reader: seed files, mutations and the contract a damaged file is held to.

One definition shared by the bounded CI run (``tests/test_fuzz.py``, a few hundred cases a reader) and
the long run (``benchmarks/fuzz_readers.py``, 10,000 and more). The contract (``docs/reliability.md``):
a reader given any file either returns a valid result (finite arrays of the documented shapes) or raises
:class:`PerfcapError` whose message names the file; never another exception, never a hang, never
gigabytes allocated because a header says a huge count.

A :class:`Target` is a reader, a check of what it returns and small valid seed files made on the spot
(a few KB, so a case takes milliseconds). :func:`cases` is the hypothesis strategy of damaged files:
1-3 mutations of a seed, drawn from

* byte level (every format): truncation at any point, bit flips, byte overwrites, inserted or deleted
  spans, a span repeated many times, random bytes, an empty file;
* binary header fields (C3D header and parameters, RIFF/WAVE chunks, MP4 boxes, ``.npy`` headers):
  edge integers (0, -1, 0x7FFF, 0xFFFF, 2**31 - 1, ...) and NaN/inf floats written into the field;
* text: a number replaced by ``nan``, ``inf``, ``1e999``, a huge integer, ``-1``, an empty string ...;
  lines deleted, swapped or repeated;
* structured: JSON and model checkpoints (torch) and ``.npz`` arrays rebuilt with one value of the
  wrong type, shape or size, NaN/inf, a huge integer, a key removed.

Seeds are compressed (``.gz``) after a text mutation or mutated compressed, at random.
"""

from __future__ import annotations

import contextlib
import gzip
import io
import json
import math
import os
import re
import resource
import signal
import struct
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from hypothesis import strategies as st

from perfcap.errors import PerfcapError

MAX_BYTES = 1 << 18  # mutated files stay under 256 KB: a case is one small file
MEMORY_LIMIT_MB = 512  # a case that raises the process's peak memory by more fails
TIMEOUT_S = 20.0  # a case still running after this has hung

EDGE_INTS = (0, 1, -1, 2, 3, 0x7F, 0x80, 0xFF, 0x100, 0x7FFF, 0x8000, 0xFFFF, 0x10000, 0x7FFFFFFF,
             0x80000000, 0xFFFFFFFF, 2**63 - 1)
EDGE_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1e-45, 3.4e38, -3.4e38, 1e9, -1.0)
# what a damaged text file may hold where a number was
WEIRD_NUMBERS = ("nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e999", "-1e999", "1e308", "0", "-0", "-1",
                 "1e-320", "2147483648", "4294967296", "9223372036854775808", "99999999999999999999999",
                 "0x10", "1_000", "", " ", "1.2.3", "\u0661\u0662", "\uff11", "1e", "--1", "true", "null")
NUMBER_RE = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
WEIRD_VALUES: tuple = (None, True, False, 0, -1, 1, 2**31, 2**63, 10**40, 1e308, math.nan, math.inf, -math.inf,
                       "", "x", "nan", [], {}, [None], {"a": 1}, [[1.0, 2.0], [3.0]], "\udcff")


# ---------------------------------------------------------------------------------------------------- seeds

@dataclass(frozen=True)
class Field:
    """A binary field of a seed: ``width`` bytes at ``offset``; ``kind`` ``"int"`` or ``"float"``."""

    offset: int
    width: int
    kind: str = "int"
    big_endian: bool = False


@dataclass
class Seed:
    """A valid file. ``data``: its bytes; ``plain``: the text inside a ``.gz`` seed (mutated then
    compressed, or ``data`` mutated); ``fields``: binary header fields; ``tree``: the parsed contents
    for structured mutation (``kind`` ``"json"``, ``"npz"`` or ``"torch"``); ``text``: numbers and lines
    are worth mutating."""

    data: bytes
    plain: bytes | None = None
    fields: list[Field] = field(default_factory=list)
    tree: Any = None
    kind: str = ""
    text: bool = False


@dataclass
class Target:
    """A reader under test. ``read(path)`` returns a result; ``check(result)`` raises AssertionError
    when that result breaks the documented shapes; ``seeds(work)`` makes the seed files (``work``: a
    folder for scratch files)."""

    name: str
    suffix: str
    read: Callable[[Path], Any]
    check: Callable[[Any], None]
    seeds: Callable[[Path], list[Seed]]
    ci_cases: int = 300
    # the most bytes of result an accepted file of N bytes may give, as a multiple of N (0: no bound):
    # memory a header's number makes the reader spend beyond what the file could hold
    growth: float = 0.0


def json_seed(doc: Any) -> Seed:
    return Seed(json.dumps(doc, indent=1).encode(), tree=doc, kind="json", text=True)


def text_seed(text: str) -> Seed:
    return Seed(text.encode(), text=True)


def gz_seed(text: str) -> Seed:
    return Seed(gzip.compress(text.encode(), mtime=0), plain=text.encode(), text=True)


def npz_seed(arrays: dict[str, np.ndarray], compressed: bool = True) -> Seed:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return Seed(buf.getvalue(), tree=dict(arrays), kind="npz")


def torch_seed(obj: dict) -> Seed:
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return Seed(buf.getvalue(), tree=obj, kind="torch")


# ------------------------------------------------------------------------------------------------ mutations

def _pos(draw, data: bytes, end: bool = False) -> int:
    return draw(st.integers(0, len(data) if end else max(len(data) - 1, 0)))


def _truncate(draw, seed: Seed, data: bytes) -> bytes:
    return data[:_pos(draw, data, end=True)]


def _bitflip(draw, seed: Seed, data: bytes) -> bytes:
    if not data:
        return data
    b = bytearray(data)
    for _ in range(draw(st.integers(1, 8))):
        i = _pos(draw, data)
        b[i] ^= 1 << draw(st.integers(0, 7))
    return bytes(b)


def _overwrite(draw, seed: Seed, data: bytes) -> bytes:
    i = _pos(draw, data, end=True)
    new = draw(st.binary(min_size=1, max_size=16))
    return data[:i] + new + data[i + len(new):]


def _insert(draw, seed: Seed, data: bytes) -> bytes:
    i = _pos(draw, data, end=True)
    return data[:i] + draw(st.binary(min_size=1, max_size=64)) + data[i:]


def _delete(draw, seed: Seed, data: bytes) -> bytes:
    i = _pos(draw, data, end=True)
    return data[:i] + data[i + draw(st.integers(1, 256)):]


def _repeat(draw, seed: Seed, data: bytes) -> bytes:
    """A span repeated up to thousands of times (a file far longer than its header says; nesting)."""
    if not data:
        return data
    i = _pos(draw, data)
    span = data[i:i + draw(st.integers(1, 64))]
    times = draw(st.sampled_from((2, 10, 100, 1000, 20000)))
    return (data[:i] + span * times + data[i:])[:MAX_BYTES]


def _empty(draw, seed: Seed, data: bytes) -> bytes:
    return b""


def _random(draw, seed: Seed, data: bytes) -> bytes:
    return draw(st.binary(min_size=1, max_size=2048))


def _header_field(draw, seed: Seed, data: bytes) -> bytes:
    """An edge integer or NaN/inf float written into one of the seed's binary header fields."""
    f = draw(st.sampled_from(seed.fields))
    if f.offset + f.width > len(data):
        return data
    order = ">" if f.big_endian else "<"
    if f.kind == "float":
        v = draw(st.sampled_from(EDGE_FLOATS))
        raw = struct.pack(order + ("f" if f.width == 4 else "d"), v)
    else:
        v = draw(st.sampled_from(EDGE_INTS)) & ((1 << (8 * f.width)) - 1)
        raw = v.to_bytes(f.width, "big" if f.big_endian else "little")
    return data[:f.offset] + raw + data[f.offset + f.width:]


def _number(draw, seed: Seed, data: bytes) -> bytes:
    """A number of a text file replaced by a weird one (NaN, inf, a huge count, not a number...)."""
    spans = [m.span() for m in NUMBER_RE.finditer(data[:65536])]
    if not spans:
        return data
    a, b = draw(st.sampled_from(spans))
    return data[:a] + draw(st.sampled_from(WEIRD_NUMBERS)).encode() + data[b:]


def _lines(draw, seed: Seed, data: bytes) -> bytes:
    """A line deleted, swapped with another or repeated many times."""
    lines = data.split(b"\n")
    i, j = draw(st.integers(0, len(lines) - 1)), draw(st.integers(0, len(lines) - 1))
    op = draw(st.sampled_from(("delete", "swap", "repeat")))
    if op == "delete":
        del lines[i]
    elif op == "swap":
        lines[i], lines[j] = lines[j], lines[i]
    else:
        lines[i:i + 1] = [lines[i]] * draw(st.sampled_from((2, 100, 5000)))
    return b"\n".join(lines)[:MAX_BYTES]


def _paths(tree: Any, limit: int = 400) -> list[tuple]:
    """Key paths to every node of a JSON-like tree (dicts, lists, tuples), breadth first, ``limit`` at most."""
    out: list[tuple] = [()]
    queue: list[tuple[tuple, Any]] = [((), tree)]
    while queue and len(out) < limit:
        path, node = queue.pop(0)
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, (list, tuple)) else ()
        for k, v in items:
            out.append(path + (k,))
            queue.append((path + (k,), v))
    return out[:limit]


def _get(tree: Any, path: tuple) -> Any:
    for k in path:
        tree = tree[k]
    return tree


def _rebuilt(tree: Any, path: tuple, value: Any, delete: bool = False) -> Any:
    """A copy of ``tree`` with the node at ``path`` replaced by ``value`` (or removed); shares the rest."""
    if not path:
        return value
    k, rest = path[0], path[1:]
    if isinstance(tree, dict):
        out = dict(tree)
        if delete and not rest:
            del out[k]
        else:
            out[k] = _rebuilt(tree[k], rest, value, delete)
        return out
    out = list(tree)
    if delete and not rest:
        del out[k]
    else:
        out[k] = _rebuilt(tree[k], rest, value, delete)
    return tuple(out) if isinstance(tree, tuple) else out


def _weird_for(draw, node: Any) -> Any:
    """A value of the wrong type, size or range for ``node`` (also tensors for tensors, arrays for arrays)."""
    if type(node).__module__.startswith("torch") and hasattr(node, "shape"):
        import torch

        t = node
        options = [torch.zeros(0), torch.zeros(()), t.reshape(-1), t.to(torch.int64), torch.zeros(t.shape + (2,))]
        if t.is_floating_point():
            options += [torch.full_like(t, math.nan), torch.full_like(t, math.inf), t * 1e30]
        if t.ndim:
            options.append(t[:1])
        return draw(st.sampled_from(options + [None, 1, "x"]))
    if isinstance(node, np.ndarray):
        return _weird_array(draw, node)
    if isinstance(node, list) and node:
        return draw(st.sampled_from((node * 50, node[:1], [node], list(reversed(node)))
                                    + tuple(WEIRD_VALUES)))
    return draw(st.sampled_from(WEIRD_VALUES))


def _weird_array(draw, a: np.ndarray) -> np.ndarray:
    with np.errstate(all="ignore"):  # a * 1e300 overflows on purpose
        return draw(st.sampled_from(_weird_arrays(a)))


def _weird_arrays(a: np.ndarray) -> list[np.ndarray]:
    options = [np.zeros(0), np.array("x"), np.array([np.nan]), a.reshape(-1), a.astype(str), a.astype(bool),
               np.array(2**62), np.full(a.shape, 2**62, np.int64), np.zeros(a.shape + (2,)),
               np.array([None], dtype=object)]
    if a.ndim:
        options += [a[:1], a[:0], np.concatenate([a] * 3)]
    if a.dtype.kind == "f":
        options += [np.full(a.shape, np.nan), np.full(a.shape, np.inf), a * 1e300]
    return options


def _tree(draw, seed: Seed, data: bytes) -> bytes:
    """One node of the seed's parsed contents replaced by a wrong-typed value, or removed; written back
    in the seed's format (JSON, torch checkpoint)."""
    path = draw(st.sampled_from(_paths(seed.tree)))
    node = _get(seed.tree, path)
    if path and draw(st.integers(0, 4)) == 0:
        tree = _rebuilt(seed.tree, path, None, delete=True)
    else:
        tree = _rebuilt(seed.tree, path, _weird_for(draw, node))
    if seed.kind == "json":
        return json.dumps(tree).encode()
    import torch

    buf = io.BytesIO()
    torch.save(tree, buf)
    return buf.getvalue()


def _npz_array(draw, seed: Seed, data: bytes) -> bytes:
    """One array of an ``.npz`` seed replaced by one of the wrong type, shape or size, or removed."""
    arrays = dict(seed.tree)
    key = draw(st.sampled_from(sorted(arrays)))
    if draw(st.integers(0, 4)) == 0:
        del arrays[key]
    else:
        arrays[key] = _weird_array(draw, arrays[key])
    buf = io.BytesIO()
    (np.savez_compressed if draw(st.booleans()) else np.savez)(buf, **arrays)
    return buf.getvalue()


def _npz_header(draw, seed: Seed, data: bytes) -> bytes:
    """An ``.npz`` whose member's ``.npy`` header declares a huge shape (or another dtype) for the few
    bytes that follow: a reader must not allocate what the header says."""
    arrays = dict(seed.tree)
    key = draw(st.sampled_from(sorted(arrays)))
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asarray(arrays[key]), allow_pickle=False)
    raw = buf.getvalue()
    new_shape = draw(st.sampled_from(("(1000000000000,)", "(4294967296, 3)", "(65536, 65536, 3)", "(-1,)", "()",
                                      "(3, 0)", "(9223372036854775807,)")))
    raw = re.sub(rb"'shape': \([^)]*\)", b"'shape': " + new_shape.encode(), raw, count=1)
    if draw(st.booleans()):
        raw = raw.replace(b"'descr': '", b"'descr': '" + draw(st.sampled_from((b"<U9", b"|O", b">f8", b"<c16"))) + b"' ,'x': '", 1)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as z:
        for k, v in arrays.items():
            if k == key:
                z.writestr(k + ".npy", raw)
            else:
                b = io.BytesIO()
                np.lib.format.write_array(b, np.asarray(v), allow_pickle=False)
                z.writestr(k + ".npy", b.getvalue())
    return out.getvalue()


BYTE_OPS = (_truncate, _bitflip, _overwrite, _insert, _delete, _repeat)


def _ops(seed: Seed, first: bool) -> list[Callable]:
    ops = list(BYTE_OPS)
    if seed.fields:
        ops += [_header_field] * 3  # header fields are where counts live: weight them up
    if seed.text:
        ops += [_number] * 3 + [_lines]
    if first:
        ops += [_empty, _random]
        if seed.kind in ("json", "torch"):
            ops += [_tree] * 4
        if seed.kind == "npz":
            ops += [_npz_array] * 3 + [_npz_header] * 2
    return ops


def cases(seeds: list[Seed]) -> st.SearchStrategy[bytes]:
    """Damaged versions of ``seeds``: 1-3 mutations (module docstring)."""

    @st.composite
    def build(draw) -> bytes:
        seed = seeds[draw(st.integers(0, len(seeds) - 1))]
        inner = seed.plain is not None and draw(st.booleans())  # mutate the text inside a .gz seed
        data = seed.plain if inner else seed.data
        view = Seed(data, None, [] if inner else seed.fields, seed.tree, "" if inner else seed.kind, seed.text)
        for k in range(draw(st.integers(1, 3))):
            op = draw(st.sampled_from(_ops(view, first=k == 0)))
            data = op(draw, view, data)
        return gzip.compress(data, mtime=0) if inner else data

    return build()


# -------------------------------------------------------------------------------------------------- running

class CaseTimeout(BaseException):
    """A case ran past :data:`TIMEOUT_S` (a hang); a BaseException so no reader's handler swallows it."""


@contextlib.contextmanager
def _time_limit(seconds: float):
    if seconds <= 0 or not hasattr(signal, "setitimer"):
        yield
        return

    def on_alarm(signum, frame):
        raise CaseTimeout(f"still running after {seconds:g} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


@dataclass
class Outcome:
    """``status``: ``"accepted"`` (a valid result), ``"refused"`` (a clean PerfcapError naming the file)
    or ``"failed"`` (anything else: ``detail`` says what)."""

    status: str
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.status != "failed"


def run_case(target: Target, path: Path, timeout_s: float = TIMEOUT_S) -> Outcome:
    """Read ``path`` with ``target`` and judge the result by the contract (module docstring)."""
    before = _peak_mb()
    try:
        # a library may warn about a damaged file (and print on stdout): the verdict is what it raises
        with _time_limit(timeout_s), open(os.devnull, "w") as null, contextlib.redirect_stdout(null), \
                warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = target.read(path)
    except PerfcapError as e:
        if path.name not in str(e):
            return Outcome("failed", f"PerfcapError without the file name: {str(e)[:300]}")
        out = Outcome("refused", str(e)[:300])
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as e:  # noqa: BLE001 - every other exception breaks the contract
        return Outcome("failed", f"{type(e).__name__}: {str(e)[:300]}")
    else:
        try:
            target.check(result)
        except (AssertionError, TypeError, ValueError, IndexError, AttributeError) as e:
            return Outcome("failed", f"invalid result: {type(e).__name__}: {str(e)[:300]}")
        size = max(path.stat().st_size, 1024)
        if target.growth and isinstance(result, np.ndarray) and result.nbytes > target.growth * size:
            return Outcome("failed", f"result of {result.nbytes} bytes from a file of {size}: a header's "
                                     "number was believed")
        out = Outcome("accepted")
    grew = _peak_mb() - before
    if grew > MEMORY_LIMIT_MB:
        return Outcome("failed", f"peak memory grew by {grew:.0f} MB on one small file")
    return out


# ----------------------------------------------------------------------------------------- result checks

def _finite(a: Any, shape: tuple, what: str, allow_nan: bool = False) -> None:
    """``a`` is an ndarray of ``shape`` (``None`` matches any size) with finite values."""
    assert isinstance(a, np.ndarray), f"{what}: not an ndarray but {type(a).__name__}"
    assert a.ndim == len(shape) and all(s is None or s == n for s, n in zip(shape, a.shape)), \
        f"{what}: shape {a.shape}, expected {shape}"
    if a.dtype.kind in "fc":
        bad = np.isinf(a) if allow_nan else ~np.isfinite(a)
        assert not bad.any(), f"{what}: non-finite values"
    else:
        assert a.dtype.kind in "iub", f"{what}: dtype {a.dtype}"


def _rate(x: Any, what: str) -> None:
    assert isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0, \
        f"{what} must be a positive finite number, got {x!r}"


def check_take(t) -> None:
    m = len(t.names)
    assert all(isinstance(n, str) for n in t.names), "names must be strings"
    _finite(t.positions, (None, m, 3), "positions")
    _finite(t.missing, (t.positions.shape[0], m), "missing")
    assert t.missing.dtype == bool, "missing must be bool"
    _rate(t.rate_hz, "rate_hz")


def check_skeleton(sk) -> None:
    j = len(sk.names)
    assert j > 0 and all(isinstance(n, str) for n in sk.names), "joint names"
    _finite(sk.offsets, (j, 3), "offsets")
    _finite(sk.parents, (j,), "parents")
    assert all(-1 <= p < i for i, p in enumerate(sk.parents)), "parents must come before children"


def check_bvh(b) -> None:
    check_skeleton(b.skeleton)
    assert len(b.joint_channels) == b.skeleton.num_joints, "one channel list per joint"
    _finite(b.motion, (None, sum(len(c) for c in b.joint_channels)), "motion")
    _rate(b.frame_time_s, "frame_time_s")
    for e in b.skeleton.end_sites.values():
        _finite(np.asarray(e), (3,), "end site")


def check_labels(lab) -> None:
    n = len(lab.frames)
    assert n > 0, "no frames"
    _finite(lab.frames, (n,), "frames")
    assert (lab.frames >= 0).all(), "negative frame index"
    _finite(lab.points, (n, None, 2), "points", allow_nan=True)  # NaN: a point not found
    _finite(lab.found, (n,), "found")
    if lab.confidence is not None:
        _finite(np.asarray(lab.confidence, float), (n,), "confidence", allow_nan=True)
    for k in ("width", "height"):
        v = getattr(lab, k)
        assert v is None or (isinstance(v, int) and not isinstance(v, bool) and 0 < v < 1 << 20), f"{k}: {v!r}"
    assert lab.fps is None or (isinstance(lab.fps, float) and math.isfinite(lab.fps) and lab.fps > 0), f"fps {lab.fps!r}"
    assert isinstance(lab.meta, dict), "meta must be a dict"


def check_audio(x) -> None:
    _finite(x, (None,), "samples")
    assert x.dtype == np.float32 and len(x) > 0, "float32 samples"


def check_video_info(info) -> None:
    _rate(info.fps, "fps")
    assert isinstance(info.n_frames, int) and info.n_frames >= 0, f"n_frames {info.n_frames!r}"
    assert 0 < info.width < 1 << 15 and 0 < info.height < 1 << 15, f"size {info.width}x{info.height}"


def check_frames(res) -> None:
    idx, imgs = res
    _finite(idx, (None,), "indices")
    assert len(idx) > 0 and (np.diff(idx) > 0).all(), "indices increasing"
    _finite(imgs, (len(idx), None, None, 3), "images")
    assert imgs.dtype == np.uint8, "uint8 images"


def check_curves(c) -> None:
    assert all(isinstance(n, str) for n in c.names), "names must be strings"
    _finite(c.values, (None, len(c.names)), "values")
    _rate(c.fps, "fps")
    assert isinstance(c.metadata, dict), "metadata must be a dict"


def check_layout(lay) -> None:
    m, j = lay.num_markers, len(lay.joint_names)
    assert m > 0 and len(set(lay.names)) == m and all(isinstance(n, str) for n in lay.names), "marker names"
    assert all(isinstance(n, str) for n in lay.joint_names), "joint names must be strings"
    _finite(lay.joints, (m, None), "joints")
    k = lay.joints.shape[1]
    _finite(lay.weights, (m, k), "weights")
    _finite(lay.offsets, (m, k, 3), "offsets")
    assert ((lay.joints >= 0) & (lay.joints < j)).all(), "joint index out of range"
    assert np.allclose(lay.weights.sum(1), 1.0) and (lay.weights >= 0).all(), "weights sum to 1"


def check_solver(s) -> None:
    check_skeleton(s.skeleton)
    check_layout(s.layout)
    m, j = s.layout.num_markers, s.skeleton.num_joints
    assert len(s.layout.joint_names) == j, "layout on the model skeleton"
    assert 0 <= s.root_joint < j and all(0 <= q < j for q in s.joints), "joint indices in range"
    _finite(s.dist_lo, (m, m), "dist_lo")
    _finite(s.dist_hi, (m, m), "dist_hi")
    for k in ("positions", "weights", "lo", "hi"):
        _finite(getattr(s.reference, k).numpy(), (None,) * getattr(s.reference, k).ndim, f"reference.{k}")
    cfg = s.model.cfg
    assert (cfg.num_markers, cfg.num_joints) == (m, len(s.joints)), "network sizes match the layout and joints"
    _finite_module(s.model)


def _finite_module(model) -> None:
    import torch

    for k, v in model.state_dict().items():
        assert torch.isfinite(v.float()).all(), f"weight {k} not finite"


def check_actor(a) -> None:
    check_skeleton(a.skeleton)
    _finite(a.config, (None, None, 3), "offsets")
    _rate(a.rate_hz if a.rate_hz else 1.0, "rate_hz")
    assert isinstance(a.frames, int) and a.frames >= 0 and isinstance(a.source, str), "frames, source"


def check_model(res) -> None:
    model = res[0] if isinstance(res, tuple) else res
    _finite_module(model)


def check_text(t) -> None:
    assert isinstance(t, str) and t.strip(), "non-empty text"


def check_dict(d) -> None:
    assert isinstance(d, dict), "a dict"


def check_settings(cfg) -> None:
    from dataclasses import fields as dc_fields

    for f in dc_fields(cfg):
        v = getattr(cfg, f.name)
        assert not isinstance(v, float) or math.isfinite(v), f"{f.name} = {v}"


# ----------------------------------------------------------------------------------------- binary fields

def c3d_parameters(data: bytes) -> dict[str, int]:
    """``{"GROUP:NAME": byte offset of its type byte}`` for every parameter of an Intel-format C3D file
    (then the dimension count, the dimensions, the data and the description length follow)."""
    out: dict[str, int] = {}
    groups: dict[int, str] = {}
    start = (data[0] - 1) * 512
    pos = start + 4
    while 0 <= start and pos + 2 < len(data):
        n_chars, group = struct.unpack_from("<bb", data, pos)
        name_end = pos + 2 + abs(n_chars)
        if n_chars == 0 or name_end + 2 > len(data):
            break
        name = data[pos + 2:name_end].decode("latin-1")
        if group < 0:
            groups[-group] = name
        else:
            out[f"{groups.get(group, group)}:{name}"] = name_end + 2
        nxt = struct.unpack_from("<h", data, name_end)[0]
        if nxt <= 0:
            break
        pos = name_end + nxt
    return out


def c3d_fields(data: bytes) -> list[Field]:
    """Header words and every parameter's name length, link, type, dimensions and first value of an
    Intel-format C3D file."""
    out = [Field(0, 1), Field(2 * 1, 2), Field(2 * 2, 2), Field(2 * 3, 2), Field(2 * 4, 2), Field(2 * 5, 2),
           Field(2 * 6, 4, "float"), Field(2 * 8, 2), Field(2 * 9, 2), Field(2 * 10, 4, "float")]
    start = (data[0] - 1) * 512
    if start < 0 or start + 4 > len(data):
        return out
    out += [Field(start + 2, 1), Field(start + 3, 1)]  # parameter blocks, processor type
    for body in c3d_parameters(data).values():
        if body + 2 > len(data):
            continue
        typ, ndim = struct.unpack_from("<bB", data, body)
        out += [Field(body - 2, 2), Field(body, 1), Field(body + 1, 1)] + [Field(body + 2 + d, 1) for d in range(ndim)]
        val = body + 2 + ndim
        if typ == 2:
            out += [Field(val, 2), Field(val, 4)]
        elif typ == 4:
            out += [Field(val, 4, "float"), Field(val, 4)]
        size = abs(typ) * math.prod(data[body + 2:body + 2 + ndim])
        out.append(Field(val + size, 1))  # description length
    return out


def riff_fields(data: bytes) -> list[Field]:
    """RIFF size, each chunk's size and the ``fmt `` fields (format, channels, rate, byte rate, block
    align, bits) of a WAV file."""
    out = [Field(4, 4)]
    pos = 12
    while pos + 8 <= len(data):
        cid, size = data[pos:pos + 4], struct.unpack_from("<I", data, pos + 4)[0]
        out.append(Field(pos + 4, 4))
        if cid == b"fmt ":
            out += [Field(pos + 8, 2), Field(pos + 10, 2), Field(pos + 12, 4), Field(pos + 16, 4),
                    Field(pos + 20, 2), Field(pos + 22, 2)]
        pos += 8 + size + (size & 1)
    return out


def bmff_fields(data: bytes) -> list[Field]:
    """Each box's size and the first 32-bit words of leaf boxes (versions, counts, timescales, sizes)
    of an MP4 (ISO BMFF) file."""
    containers = {b"moov", b"trak", b"mdia", b"minf", b"stbl", b"dinf", b"edts", b"udta"}
    out: list[Field] = []

    def walk(a: int, b: int) -> None:
        pos = a
        while pos + 8 <= b and len(out) < 400:
            size, kind = struct.unpack_from(">I", data, pos)[0], data[pos + 4:pos + 8]
            out.append(Field(pos, 4, big_endian=True))
            if size < 8:
                return
            if kind in containers:
                walk(pos + 8, min(pos + size, b))
            elif kind == b"stsd":
                walk(pos + 16, min(pos + size, b))
            elif kind != b"mdat":
                out.extend(Field(pos + 8 + 4 * k, 4, big_endian=True) for k in range(min(8, (size - 8) // 4)))
                if kind in (b"avc1", b"mp4v"):  # sample entry: width and height words
                    out.extend([Field(pos + 32, 2, big_endian=True), Field(pos + 34, 2, big_endian=True)])
            pos += size

    walk(0, len(data))
    return out


# -------------------------------------------------------------------------------------------- seed makers

def _small_take():
    from perfcap.body.c3d import MarkerTake

    rng = np.random.default_rng(0)
    pos = rng.uniform(-50, 150, (5, 3, 3))
    miss = np.zeros((5, 3), bool)
    miss[2, 1] = True
    pos[miss] = 0.0
    return MarkerTake(["Sub:LFHD", "RFHD", "C7"], pos, miss, 100.0)


def c3d_bytes(scale: float = -1.0, frames: int = 5) -> bytes:
    """A tiny C3D file written with the ``c3d`` package: 3 markers, ``frames`` frames at 100 Hz, one
    residual < 0 (missing); ``scale`` < 0 stores floats, > 0 scaled int16."""
    import warnings

    import c3d as c3dpkg

    w = c3dpkg.Writer(point_rate=100.0, point_scale=scale)
    w.set_point_labels(["Sub:LFHD", "RFHD", "C7"])
    rng = np.random.default_rng(1)
    for f in range(frames):
        pts = np.zeros((3, 5))
        pts[:, :3] = rng.uniform(-500, 1500, (3, 3))
        pts[:, 3] = -1.0 if f == 2 else 0.5
        w.add_frames([(pts, np.zeros((0, 0)))])
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        w.write(buf)
    return buf.getvalue()


def _c3d_seed(data: bytes) -> Seed:
    fields = c3d_fields(data)
    start = (struct.unpack_from("<H", data, 16)[0] - 1) * 512  # header word 9: first data block
    fields += [Field(start + 4 * k, 4, "float") for k in range(16) if start + 4 * k + 4 <= len(data)]
    return Seed(data, fields=fields)


def _c3d_seeds(work: Path) -> list[Seed]:
    from perfcap.config import shared_path

    seeds = [_c3d_seed(c3d_bytes(-1.0)), _c3d_seed(c3d_bytes(0.1, frames=4))]
    # a real file with analog channels and force plates (9 KB), read by ezc3d
    seeds.append(_c3d_seed(shared_path("data", "mocap", "c3d-test-suite", "ezc3d", "FP_Type3.c3d").read_bytes()))
    return seeds


def _take_seeds(suffix: str) -> Callable[[Path], list[Seed]]:
    def make(work: Path) -> list[Seed]:
        from perfcap.body.c3d import write_markers

        p = write_markers(work / f"seed{suffix}", _small_take())
        if suffix == ".npz":
            with np.load(p) as z:
                arrays = {k: z[k] for k in z.files}
            return [npz_seed(arrays), npz_seed(arrays, compressed=False)]
        return [text_seed(p.read_text())]

    return make


BVH_TEXT = """HIERARCHY
ROOT Hips
{
  OFFSET 0.0 90.0 0.0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Spine
  {
    OFFSET 0.0 10.0 0.0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT Head
    {
      OFFSET 0.0 30.0 1.5
      CHANNELS 3 Xrotation Yrotation Zrotation
      End Site
      {
        OFFSET 0.0 12.0 0.0
      }
    }
  }
  JOINT LeftLeg
  {
    OFFSET 9.0 -5.0 0.0
    CHANNELS 3 Zrotation Xrotation Yrotation
  }
}
MOTION
Frames: 4
Frame Time: 0.0333333
0.0 90.0 0.0 0.0 0.0 0.0 1.0 2.0 3.0 0.0 0.0 0.0 5.0 0.0 0.0
0.5 90.1 0.2 1.0 2.0 3.0 1.5 2.5 3.5 1.0 1.0 1.0 6.0 0.0 0.0
1.0 90.2 0.4 2.0 4.0 6.0 2.0 3.0 4.0 2.0 2.0 2.0 7.0 0.0 0.0
1.5 90.3 0.6 3.0 6.0 9.0 2.5 3.5 4.5 3.0 3.0 3.0 8.0 0.0 0.0
"""


def _small_labels():
    from perfcap.face.labels import Labels

    rng = np.random.default_rng(2)
    pts = rng.uniform(5, 60, (3, 5, 2)).astype(np.float32)
    found = np.array([True, False, True])
    pts[1] = np.nan
    return Labels(np.array([0, 3, 7]), pts, found, np.array([0.9, 0.1, 0.8]), 64, 48, 25.0, {"actor": "x"})


def _label_seeds(name: str) -> Callable[[Path], list[Seed]]:
    def make(work: Path) -> list[Seed]:
        from perfcap.face.labels import pts_text, save_labels

        lab = _small_labels()
        if name.endswith(".pts"):
            return [text_seed(pts_text(lab.points[0]))]
        p = save_labels(lab, work / name)
        if name.endswith(".npz"):
            with np.load(p) as z:
                return [npz_seed({k: z[k] for k in z.files})]
        if name.endswith(".gz"):
            return [gz_seed(gzip.decompress(p.read_bytes()).decode())]
        if name.endswith(".json"):
            return [json_seed(json.loads(p.read_text()))]
        return [text_seed(p.read_text())]

    return make


def _audio_seeds(work: Path) -> list[Seed]:
    import soundfile as sf

    t = np.arange(2000) / 8000.0
    stereo = np.stack([np.sin(2 * np.pi * 440 * t), 0.5 * np.sin(2 * np.pi * 220 * t)], axis=1) * 0.5
    out = []
    for name, x, sr, sub in (("s16.wav", stereo, 8000, "PCM_16"), ("f32.wav", stereo[:1600, 0], 16000, "FLOAT"),
                             ("a.flac", stereo[:1000], 22050, "PCM_16")):
        sf.write(work / name, x, sr, subtype=sub)
        data = (work / name).read_bytes()
        out.append(Seed(data, fields=riff_fields(data) if name.endswith(".wav") else []))
    return out


def _video_seeds(work: Path) -> list[Seed]:
    from perfcap.face.video import VideoWriter

    rng = np.random.default_rng(3)
    p = work / "seed.mp4"
    with VideoWriter(p, 10, 32, 24) as vw:
        for _ in range(4):
            vw.write(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8))
    data = p.read_bytes()
    return [Seed(data, fields=bmff_fields(data))]


def _curves_seeds(fmt: str) -> Callable[[Path], list[Seed]]:
    def make(work: Path) -> list[Seed]:
        from perfcap.anim.curves import Curves, to_csv, to_json

        c = Curves(["jawOpen", "smile"], np.linspace(0, 1, 12).reshape(6, 2), 30.0, {"source": "x.wav"})
        return [json_seed(json.loads(to_json(c)))] if fmt == "json" else [text_seed(to_csv(c))]

    return make


SMALL_LAYOUT = {
    "format": "perfcap-layout/1", "units": "cm", "skeleton": ["Hips", "Spine", "Head"],
    "markers": [
        {"name": "LFHD", "description": "left front head", "skin": [{"joint": "Head", "weight": 1.0, "offset": [4.0, 8.0, 6.0]}]},
        {"name": "STRN", "skin": [{"joint": "Spine", "weight": 0.75, "offset": [0.0, 5.0, 10.0]},
                                  {"joint": "Hips", "weight": 0.25, "offset": [0.0, 20.0, 11.0]}]},
        {"name": "LASI", "skin": [{"joint": "Hips", "weight": 1.0, "offset": [10.0, 3.0, 8.0]}]},
    ],
}


_SOLVER = None


def shipped_solver():
    """The shipped body solver, loaded once (actor profiles are read against it)."""
    global _SOLVER
    if _SOLVER is None:
        from perfcap.body.solve import load_solver

        _SOLVER = load_solver()
    return _SOLVER


def _actor_seeds(work: Path) -> list[Seed]:
    from perfcap.body.actor import Actor

    s = shipped_solver()
    a = Actor(s.layout.offsets * (s.layout.weights > 0)[..., None], s.skeleton, "rom.c3d", 900, 120.0)
    return [json_seed(a.to_dict(s.layout.names))]


def _body_model_seeds(work: Path) -> list[Seed]:
    """The shipped model file with its solver networks swapped for a tiny one (same layout, skeleton,
    ranges, configuration network)."""
    import torch

    from perfcap.body.model import ModelConfig, Solver
    from perfcap.body.solve import DEFAULT_MODEL, read_model_file

    ck = dict(read_model_file(DEFAULT_MODEL))
    cfg = dict(ck["model_cfg"], width=8, blocks=1)
    torch.manual_seed(0)
    ck["model_cfg"], ck["model"] = cfg, {k: v.half() for k, v in Solver(ModelConfig(**cfg)).state_dict().items()}
    if "first_pass" in ck:
        ck["first_pass"] = ck["model"]
    return [torch_seed(ck)]


def _speech_model_seeds(work: Path) -> list[Seed]:
    import torch

    from perfcap.speech.model import UNet1D, UNetConfig, save

    torch.manual_seed(0)
    save(UNet1D(UNetConfig(widths=(4, 6), kernel=3)), work / "speech.pt", {"note": "fuzz seed"})
    return [Seed((work / "speech.pt").read_bytes(), tree=torch.load(work / "speech.pt", weights_only=True), kind="torch")]


def _face_model_seeds(work: Path) -> list[Seed]:
    import torch

    from perfcap.face.model import LandmarkNet, ModelConfig

    torch.manual_seed(0)
    cfg = ModelConfig(n_points=5, size=16, widths=(4,), stem=4, blocks=1, hidden=8)
    sd = {k: (v.half() if v.is_floating_point() else v) for k, v in LandmarkNet(cfg).state_dict().items()}
    return [torch_seed({"format": "perfcap-face-model", "version": 1, "model": sd, "model_config": cfg.to_dict(),
                        "meta": {"fps": 25.0}, "step": 10, "train_time_s": 1.0, "history": []})]


SOLVE_TOML = """# solve settings
plan_frames = 500
calibrate = true
calibrate_shrink = 0.25
gap_fill = "spline"
max_gap_s = 0.2
precision = "fp32"
chunk_frames = 4096
"""


def _train_config_seeds(work: Path) -> list[Seed]:
    from perfcap.config import REPO_ROOT

    return [text_seed((REPO_ROOT / "configs" / "body_default.toml").read_text())]


# ------------------------------------------------------------------------------------------------ targets

def _read_markers(p: Path):
    from perfcap.body.c3d import read_markers

    return read_markers(p)


def _take_frames(p: Path):
    """A C3D take streamed from disk (``perfcap body solve``'s reader), every frame read."""
    from perfcap.body.c3d import take_frames
    from perfcap.body.layout import layout_from_dict

    # the seeds' markers: the written ones' and FP_Type3's pelvis
    names = ["LFHD", "RFHD", "C7", "LPSIS", "RASIS"]
    layout = layout_from_dict(dict(SMALL_LAYOUT, markers=[
        {"name": n, "skin": [{"joint": "Hips", "weight": 1.0, "offset": [0.0, 0.0, 0.0]}]} for n in names]))
    frames, rate = take_frames(p, layout)
    return (*frames.read(0, len(frames)), rate)


def check_take_frames(res) -> None:
    pos, miss, rate = res
    _finite(pos, (None, None, 3), "positions")
    _finite(miss, pos.shape[:2], "missing")
    assert miss.dtype == bool, "missing must be bool"
    _rate(rate, "rate_hz")


def _read_bvh(p: Path):
    from perfcap.anim.bvh import read_bvh

    return read_bvh(p)


def _load_labels(p: Path):
    from perfcap.face.labels import load_labels

    return load_labels(p)


def _load_audio(p: Path):
    from perfcap.speech.audio import load

    return load(p)


def _video_info(p: Path):
    from perfcap.face.video import video_info

    return video_info(p)


def _read_frames(p: Path):
    from perfcap.face.video import read_frames

    return read_frames(p)


def _read_frames_2_3(p: Path):
    from perfcap.face.video import read_frames

    return read_frames(p, [2, 3])  # from frame 2: the seek path


def check_frames_2_3(res) -> None:
    check_frames(res)
    assert res[0].tolist() == [2, 3], f"frames {res[0].tolist()} for [2, 3]"


def _read_curves(p: Path):
    from perfcap.anim.curves import read

    return read(p)


def _read_layout(p: Path):
    from perfcap.body.layout import read_layout

    return read_layout(p)


def _read_actor(p: Path):
    from perfcap.body.actor import read_actor

    return read_actor(p, shipped_solver())


def _load_solver(p: Path):
    from perfcap.body.solve import load_solver

    return load_solver(p)


def _load_speech_model(p: Path):
    from perfcap.speech.infer import load_model

    return load_model(p)


def _load_face_model(p: Path):
    from perfcap.face.train import load_model

    return load_model(p)


def _read_transcript(p: Path):
    from perfcap.speech.finetune import read_transcript

    return read_transcript(p)


def _solve_config(p: Path):
    from perfcap.body.solve import SolveConfig

    return SolveConfig.load(p)


def _train_config(p: Path):
    from perfcap.body.train import TrainConfig

    return TrainConfig.load(p)


def _read_document(p: Path):
    from perfcap.anim.io import read_document

    return read_document(p, "a JSON document")


TARGETS: dict[str, Target] = {t.name: t for t in (
    Target("c3d", ".c3d", _read_markers, check_take, _c3d_seeds),
    Target("c3d-stream", ".c3d", _take_frames, check_take_frames, _c3d_seeds),
    Target("trc", ".trc", _read_markers, check_take, _take_seeds(".trc")),
    Target("take-csv", ".csv", _read_markers, check_take, _take_seeds(".csv")),
    Target("take-npz", ".npz", _read_markers, check_take, _take_seeds(".npz")),
    Target("bvh", ".bvh", _read_bvh, check_bvh, lambda w: [text_seed(BVH_TEXT)]),
    Target("bvh.gz", ".bvh.gz", _read_bvh, check_bvh, lambda w: [gz_seed(BVH_TEXT)]),
    Target("labels-csv", ".csv", _load_labels, check_labels, _label_seeds("l.csv")),
    Target("labels-csv.gz", ".csv.gz", _load_labels, check_labels, _label_seeds("l.csv.gz")),
    Target("labels-json", ".json", _load_labels, check_labels, _label_seeds("l.json")),
    Target("labels-npz", ".npz", _load_labels, check_labels, _label_seeds("l.npz")),
    Target("labels-pts", "_000007.pts", _load_labels, check_labels, _label_seeds("l.pts")),
    # float32 at 16 kHz from 8 kHz 16-bit PCM is 4 bytes a byte; FLAC of silence a few thousand
    Target("audio", ".wav", _load_audio, check_audio, _audio_seeds, growth=10_000),
    Target("video-info", ".mp4", _video_info, check_video_info, _video_seeds),
    Target("video-frames", ".mp4", _read_frames, check_frames, _video_seeds),
    Target("video-seek", ".mp4", _read_frames_2_3, check_frames_2_3, _video_seeds),
    Target("curves-json", ".json", _read_curves, check_curves, _curves_seeds("json")),
    Target("curves-csv", ".csv", _read_curves, check_curves, _curves_seeds("csv")),
    Target("layout", ".json", _read_layout, check_layout, lambda w: [json_seed(SMALL_LAYOUT)]),
    Target("actor", ".json", _read_actor, check_actor, _actor_seeds),
    Target("body-model", ".pt", _load_solver, check_solver, _body_model_seeds),
    Target("speech-model", ".pt", _load_speech_model, check_model, _speech_model_seeds),
    Target("face-model", ".pt", _load_face_model, check_model, _face_model_seeds),
    Target("transcript", ".txt", _read_transcript, check_text, lambda w: [text_seed("Hello there, this is take 3.\n")]),
    Target("solve-config", ".toml", _solve_config, check_settings, lambda w: [text_seed(SOLVE_TOML)]),
    Target("train-config", ".toml", _train_config, check_settings, _train_config_seeds),
    Target("document-json", ".json", _read_document, check_dict, lambda w: [json_seed(SMALL_LAYOUT)]),
)}


def case_path(work: Path, target: Target) -> Path:
    """Where a case of ``target`` is written (its suffix picks the reader's format)."""
    return work / f"case{target.suffix}"


# ------------------------------------------------------------------------------------------------- drivers

@dataclass
class Tally:
    """Cases run on one target and how they ended; ``failures``: the first few ``(detail, case bytes)``."""

    cases: int = 0
    refused: int = 0
    accepted: int = 0
    failed: int = 0
    failures: list[tuple[str, bytes]] = field(default_factory=list)
    kinds: dict[str, int] = field(default_factory=dict)  # failure detail's first words -> count

    def add(self, o: Outcome, data: bytes, keep: int = 5) -> None:
        self.cases += 1
        if o.status == "refused":
            self.refused += 1
        elif o.status == "accepted":
            self.accepted += 1
        else:
            self.failed += 1
            kind = o.detail.split(":")[0]
            self.kinds[kind] = self.kinds.get(kind, 0) + 1
            if len(self.failures) < keep:
                self.failures.append((o.detail, data))


def fuzz(target: Target, n: int, work: Path, *, derandomize: bool = True, seed: int | None = None,
         check: bool = False, deadline_ms: float | None = None) -> Tally:
    """Run ``n`` hypothesis cases of ``target`` with files in ``work``.

    ``check``: fail on the first unclean case (an AssertionError, shrunk by hypothesis to a small
    example: the CI run); otherwise count every case and keep going (the long run, no shrinking).
    """
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hseed

    seeds = target.seeds(work)
    path = case_path(work, target)
    path.write_bytes(seeds[0].data)
    run_case(target, path)  # imports and caches warm: the first case is timed like the others
    tally = Tally()
    phases = [Phase.explicit, Phase.generate] + ([Phase.shrink] if check else [])

    @settings(max_examples=n, database=None, derandomize=derandomize and seed is None, phases=phases,
              deadline=deadline_ms, print_blob=False, suppress_health_check=list(HealthCheck))
    @given(cases(seeds))
    def one(data: bytes) -> None:
        path.write_bytes(data)
        o = run_case(target, path)
        if check:
            assert o.ok, f"{target.name}: {o.detail}"
        tally.add(o, data)

    if seed is not None:
        one = hseed(seed)(one)
    one()
    return tally
