"""Fuzzing every reader (issue 13): a bounded, derandomized hypothesis run of each target in
:mod:`perfcap.testing.fuzz`, a few hundred damaged files a reader. Each must end in a valid result or a
:class:`~perfcap.errors.PerfcapError` naming the file: anything else fails, shrunk to a small example.
The long run (10,000 a reader) is ``benchmarks/fuzz_readers.py``."""

from __future__ import annotations

import numpy as np
import pytest

from perfcap.errors import PerfcapError
from perfcap.testing.fuzz import TARGETS, Seed, Target, case_path, fuzz, run_case

DEADLINE_MS = 5000  # one small file: far above a case's milliseconds, below a hang (2 shared cores)


@pytest.mark.parametrize("name", list(TARGETS))
def test_reader_survives_damaged_files(name, tmp_path):
    target = TARGETS[name]
    tally = fuzz(target, target.ci_cases, tmp_path, derandomize=True, check=True, deadline_ms=DEADLINE_MS)
    assert tally.cases == target.ci_cases
    # the mutations reach the reader's checks, and the seeds themselves are valid
    assert tally.refused > 0 and tally.failed == 0


@pytest.mark.parametrize("name", list(TARGETS))
def test_every_seed_reads(name, tmp_path):
    target = TARGETS[name]
    for seed in target.seeds(tmp_path):
        p = case_path(tmp_path, target)
        p.write_bytes(seed.data)
        assert run_case(target, p).status == "accepted", f"{name}: a seed does not read"


def test_run_case_judges_by_the_contract(tmp_path):
    p = tmp_path / "x.bin"
    p.write_bytes(b"x")

    def target(read, check=lambda r: None) -> Target:
        return Target("t", ".bin", read, check, lambda w: [Seed(b"x")])

    assert run_case(target(lambda q: 1), p).status == "accepted"
    assert run_case(target(lambda q: (_ for _ in ()).throw(PerfcapError(f"{q}: bad"))), p).status == "refused"
    unnamed = run_case(target(lambda q: (_ for _ in ()).throw(PerfcapError("bad"))), p)
    assert unnamed.status == "failed" and "without the file name" in unnamed.detail
    other = run_case(target(lambda q: [][1]), p)
    assert other.status == "failed" and other.detail.startswith("IndexError")

    def bad_shape(r):
        assert r.shape == (3,), "shape"

    assert run_case(target(lambda q: np.zeros(2), bad_shape), p).status == "failed"
    hang = run_case(target(lambda q: __import__("time").sleep(5)), p, timeout_s=0.2)
    assert hang.status == "failed" and "CaseTimeout" in hang.detail


def _npz_bytes(arrays: dict, huge: str | None = None) -> bytes:
    """An uncompressed npz of ``arrays``; ``huge``: that member's header declares 10**12 elements."""
    import io
    import zipfile

    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as z:
        for k, v in arrays.items():
            b = io.BytesIO()
            np.lib.format.write_array(b, np.asarray(v))
            raw = b.getvalue()
            if k == huge:
                raw = raw.replace(str(np.asarray(v).shape).replace(",)", ",)").encode(), b"(1000000000000,)", 1)
            z.writestr(k + ".npy", raw)
    return out.getvalue()


def _seed(name: str, tmp_path, k: int = 0):
    return TARGETS[name].seeds(tmp_path)[k]


def _model_tree(name: str, tmp_path, change) -> bytes:
    import io

    import torch

    tree = _seed(name, tmp_path).tree
    tree = change(dict(tree))
    buf = io.BytesIO()
    torch.save(tree, buf)
    return buf.getvalue()


def _json(name: str, tmp_path, change) -> bytes:
    import copy
    import json

    doc = copy.deepcopy(_seed(name, tmp_path).tree)
    change(doc)
    return json.dumps(doc).encode()


def _big_config(tree: dict, key: str, field: str) -> dict:
    """The model config's ``field`` set to 2**31 (each of a tuple's): a network of petabytes."""
    big = [2**31] * len(tree[key][field]) if isinstance(tree[key][field], (list, tuple)) else 2**31
    tree[key] = dict(tree[key], **{field: big})
    return tree


def _nan_weight(tree: dict, key: str) -> dict:
    sd = dict(tree[key])
    k = next(k for k, v in sd.items() if v.is_floating_point())
    sd[k] = sd[k].float() * float("nan")
    tree[key] = sd
    return tree


def _wide_csv(t) -> bytes:
    """A take CSV whose header names 2,333 markers over 20,000 short rows (1 GB before the fix)."""
    head = "frame,time_s," + ",".join(f"M{i}.{a}" for i in range(2333) for a in "xyz")
    return (head + "\n" + "0,0,1,2,3\n" * 20000).encode()


def _wide_trc(t) -> bytes:
    """A TRC whose NumMarkers (3,000, with as many names) pads 20,000 short lines (1.4 GB before the fix)."""
    names = "\t\t\t".join(f"M{i}" for i in range(3000))
    head = ["PathFileType\t4\t(X/Y/Z)\tx.trc", "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits",
            "100\t100\t20000\t3000\tmm", "Frame#\tTime\t" + names, ""]
    return ("\n".join(head) + "\n" + "1\t0\t1\t2\t3\n" * 20000).encode()


def _wav_rate(t, rate: int) -> bytes:
    import struct

    data = bytearray(_seed("audio", t).data)
    data[24:28], data[28:32] = struct.pack("<I", rate), struct.pack("<I", 4 * rate)
    return bytes(data)


def _c3d_scale(t) -> bytes:
    """The integer C3D seed with POINT:SCALE 1e38: positions beyond float32."""
    import struct

    from perfcap.testing.fuzz import c3d_parameters

    data = bytearray(_seed("c3d", t, 1).data)
    at = c3d_parameters(bytes(data))["POINT:SCALE"] + 2
    data[at:at + 4] = struct.pack("<f", 1e38)
    return bytes(data)


# One damaged file for each bug the fuzzer found (before the fix: the exception in the comment).
REGRESSIONS = {
    "take-csv 7,000-column header": ("take-csv", _wide_csv),  # 1 GB allocated
    "trc 3,000 markers, short lines": ("trc", _wide_trc),  # 1.4 GB of padding
    "audio 1 Hz": ("audio", lambda t: _wav_rate(t, 1)),  # a 120 KB file resampled to 11 GB
    "c3d-stream scale 1e38": ("c3d-stream", _c3d_scale),  # inf in the float32 positions
    "take-csv latin-1 name": ("take-csv", lambda t: _seed("take-csv", t).data.replace(b"C7", b"M\xfcller")),  # UnicodeDecodeError
    "take-npz huge header": ("take-npz", lambda t: _npz_bytes(_seed("take-npz", t).tree, huge="missing")),  # MemoryError
    "take-npz bad zip": ("take-npz", lambda t: _seed("take-npz", t).data[:-30]),  # BadZipFile
    "labels-npz huge header": ("labels-npz", lambda t: _npz_bytes(_seed("labels-npz", t).tree, huge="points")),
    "labels-csv.gz corrupt": ("labels-csv.gz", lambda t: _seed("labels-csv.gz", t).data[:40]),  # EOFError, zlib.error
    "labels-json frame 1e300": ("labels-json", lambda t: _json("labels-json", t, lambda d: d["frames"][0].update(frame=1e300))),  # OverflowError
    "labels-json n_points 1e9": ("labels-json", lambda t: _json("labels-json", t, lambda d: d.update(n_points=10**9))),
    "labels-json confidence list": ("labels-json", lambda t: _json("labels-json", t, lambda d: d["frames"][0].update(confidence=[1]))),  # TypeError
    "labels-json ragged points": ("labels-json", lambda t: _json("labels-json", t, lambda d: d["frames"][0]["points"][0].append(3))),  # ValueError
    "labels-json duplicate frame": ("labels-json", lambda t: _json("labels-json", t, lambda d: d["frames"][1].update(frame=0))),  # no file name
    "labels-pts 1e39": ("labels-pts", lambda t: b"version: 1\nn_points: 2\n{\n1e39 2\n3 4\n}\n"),  # inf in float32
    "curves-json NaN": ("curves-json", lambda t: _json("curves-json", t, lambda d: d["curves"]["smile"].__setitem__(0, float("nan")))),
    "curves-json no names": ("curves-json", lambda t: _json("curves-json", t, lambda d: d.update(names=[]))),  # ValueError
    "curves-csv empty header": ("curves-csv", lambda t: b"\n1,2\n"),  # IndexError
    "layout marker not an object": ("layout", lambda t: _json("layout", t, lambda d: d["markers"].__setitem__(0, []))),  # AttributeError
    "layout weight 1e40": ("layout", lambda t: _json("layout", t, lambda d: d["markers"][0]["skin"][0].update(weight=10**40))),  # TypeError
    "actor nested 100000 deep": ("actor", lambda t: b"[" * 100000),  # RecursionError
    "actor frames inf": ("actor", lambda t: _json("actor", t, lambda d: d.update(frames=float("inf")))),  # OverflowError
    "bvh joint inside an end site": ("bvh", lambda t: _seed("bvh", t).data.replace(b"OFFSET 0.0 12.0 0.0", b"OFFSET 0.0 12.0 0.0\nJOINT X\n{\nOFFSET 0 1 0\n}", 1)),
    "bvh.gz corrupt": ("bvh.gz", lambda t: _seed("bvh.gz", t).data[:60] + b"\xff" * 8 + _seed("bvh.gz", t).data[68:]),  # zlib.error
    "solve-config nan": ("solve-config", lambda t: _seed("solve-config", t).data.replace(b"max_gap_s = 0.2", b"max_gap_s = nan")),
    "body-model width 2**31": ("body-model", lambda t: _model_tree("body-model", t, lambda d: _big_config(d, "model_cfg", "width"))),
    "body-model NaN weight": ("body-model", lambda t: _model_tree("body-model", t, lambda d: _nan_weight(d, "model"))),
    "body-model weights not a table": ("body-model", lambda t: _model_tree("body-model", t, lambda d: dict(d, model=3))),  # AttributeError
    "body-model layout off the skeleton": ("body-model", lambda t: _model_tree("body-model", t, lambda d: dict(d, skeleton=dict(d["skeleton"], names=["J%d" % i for i in range(22)])))),  # no file name
    "body-model config net width 2**31": ("body-model", lambda t: _model_tree("body-model", t, lambda d: _big_config(d, "config_net_cfg", "width"))),
    "body-model config net NaN weight": ("body-model", lambda t: _model_tree("body-model", t, lambda d: _nan_weight(d, "config_net"))),
    "body-model config net for other markers": ("body-model", lambda t: _model_tree("body-model", t, lambda d: dict(d, config_net_cfg=dict(d["config_net_cfg"], num_markers=40)))),
    "body-model scalar reference": ("body-model", lambda t: _model_tree("body-model", t, lambda d: dict(d, reference=dict(d["reference"], positions=1.0)))),  # IndexError
    "speech-model widths 2**31": ("speech-model", lambda t: _model_tree("speech-model", t, lambda d: _big_config(d, "config", "widths"))),
    "face-model hidden 2**31": ("face-model", lambda t: _model_tree("face-model", t, lambda d: _big_config(d, "model_config", "hidden"))),
    "face-model NaN weight": ("face-model", lambda t: _model_tree("face-model", t, lambda d: _nan_weight(d, "model"))),
}


@pytest.mark.parametrize("case", list(REGRESSIONS))
def test_found_damage_is_read_or_refused_cleanly(case, tmp_path):
    name, make = REGRESSIONS[case]
    target = TARGETS[name]
    data = make(tmp_path)
    p = case_path(tmp_path, target)
    p.write_bytes(data)
    o = run_case(target, p)
    assert o.ok, f"{case}: {o.detail}"
    if case not in ("take-csv latin-1 name", "c3d-stream scale 1e38"):
        assert o.status == "refused", f"{case}: accepted"
