"""The C3D sample suite against the table in docs/reliability.md: every file that ezc3d or the c3d package
reads loads (frames x markers at the rate the table gives), the rest are refused with a PerfcapError naming
the file; and the damaged C3D files the fuzzer found, which crashed ezc3d or made it allocate gigabytes,
are read or refused cleanly."""

from __future__ import annotations

import contextlib
import os
import re
import struct
import warnings

import numpy as np
import pytest

from perfcap.body.c3d import read_markers
from perfcap.config import REPO_ROOT, shared_path
from perfcap.errors import PerfcapError
from perfcap.testing.fuzz import c3d_bytes, c3d_parameters

ROW = re.compile(r"^\| (\S+\.c3d) \| (\w+) \| ([^|]+) \| ([^|]+) \| ([^|]+) \|$", re.M)


def _doc_table() -> dict[str, str]:
    text = (REPO_ROOT / "docs" / "reliability.md").read_text()
    section = text.split("## C3D sample suite", 1)[1].split("\n## ", 1)[0]
    return {m.group(1): m.group(5).strip() for m in ROW.finditer(section)}


def _ezc3d_reads(path) -> bool:
    import ezc3d

    try:
        with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
            ezc3d.c3d(str(path))
        return True
    except Exception:  # noqa: BLE001 - any refusal counts
        return False


def _c3d_reads(path) -> bool:
    import c3d

    try:
        with open(path, "rb") as h, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for _ in c3d.Reader(h).read_frames():
                pass
        return True
    except Exception:  # noqa: BLE001
        return False


def test_sample_suite_matches_the_documented_table():
    root = shared_path("data", "mocap", "c3d-test-suite")  # missing shared data: a clear error, not a skip
    files = {f.relative_to(root).as_posix(): f for f in sorted(root.rglob("*.c3d"))}
    table = _doc_table()
    assert len(files) >= 20 and set(files) == set(table), "docs/reliability.md lists another set of files"
    for rel, f in files.items():
        want = table[rel]
        if _ezc3d_reads(f) or _c3d_reads(f):
            t = read_markers(f)
            assert want == f"loads {t.num_frames} x {t.num_markers} at {t.rate_hz:g} Hz", rel
            assert t.positions.shape == (t.num_frames, t.num_markers, 3) and np.isfinite(t.positions).all()
        else:
            with pytest.raises(PerfcapError, match=re.escape(f.name)):
                read_markers(f)
            assert want.startswith("refused"), rel


def _damaged(change) -> bytes:
    data = bytearray(c3d_bytes(-1.0))
    change(data, c3d_parameters(bytes(data)))
    return bytes(data)


def _set(key: str, offset: int, value: bytes):
    def change(data: bytearray, params: dict[str, int]) -> None:
        at = params[key] + offset
        data[at:at + len(value)] = value
    return change


DAMAGED = {  # what the fuzzer found; each crashed ezc3d (segfault) or made it allocate > 1 GB
    "POINT:USED -1": _set("POINT:USED", 2, struct.pack("<h", -1)),
    "POINT:USED stored as text": _set("POINT:USED", 0, b"\xff"),
    "POINT:LABELS without dimensions": _set("POINT:LABELS", 1, b"\x00"),
    "255 dimensions": _set("POINT:RATE", 1, b"\xff"),
    "description length -1": _set("ANALOG:SCALE", 3, b"\xff"),
    "ANALOG:RATE 1e9 Hz": _set("ANALOG:RATE", 2, struct.pack("<f", 1e9)),
}


@pytest.mark.parametrize("name", list(DAMAGED))
def test_damaged_c3d_is_read_or_refused_cleanly(tmp_path, name):
    import resource

    p = tmp_path / "damaged.c3d"
    p.write_bytes(_damaged(DAMAGED[name]))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    try:
        t = read_markers(p)  # the c3d package reads what ezc3d must not be given
        assert t.positions.shape == (5, 3, 3) and np.isfinite(t.positions).all()
    except PerfcapError as e:
        assert p.name in str(e)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 256 * 1024  # KiB
