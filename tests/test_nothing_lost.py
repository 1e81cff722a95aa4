"""Nothing lost: a ``kill -9`` during a long write, batch solving, data generation or training leaves the
last good output or none, never half a file, and the next run goes on from what was kept. A full disk
and a folder that cannot be written are one clear error with nothing left behind.

Every kill here is a real SIGKILL of a child process at a moment it is writing.
"""

from __future__ import annotations

import contextlib
import os
import resource
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from perfcap.anim.bvh import read_bvh
from perfcap.anim.io import PARTIAL, write_text_atomic
from perfcap.body.c3d import MarkerTake, read_markers, write_markers
from perfcap.cli.main import main
from perfcap.config import shared_path


def _start(code: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _kill_when(proc: subprocess.Popen, ready, timeout_s: float = 180.0) -> None:
    """SIGKILL ``proc`` as soon as ``ready()`` is true; fail if it ends or times out first."""
    t0 = time.monotonic()
    while not ready():
        if proc.poll() is not None:
            pytest.fail(f"the process ended before it could be killed: {proc.stderr.read()[-2000:]}")
        if time.monotonic() - t0 > timeout_s:
            proc.kill()
            pytest.fail("the moment to kill never came")
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


def _partials(folder: Path) -> list[Path]:
    return sorted(folder.rglob(f"*{PARTIAL}*"))


@pytest.fixture(scope="module")
def long_take(tmp_path_factory) -> Path:
    """The real CMU 85_02 capture (120 Hz) played 8 times: long enough to be killed while its BVH is written."""
    t = read_markers(shared_path("data", "mocap", "real", "85_02.c3d"))
    p = tmp_path_factory.mktemp("take") / "long.npz"
    write_markers(p, MarkerTake(t.names, np.tile(t.positions, (8, 1, 1)), np.tile(t.missing, (8, 1)), t.rate_hz))
    return p


def test_killed_solve_keeps_the_last_good_output_and_the_next_write_clears_its_leftover(long_take, tmp_path):
    out = tmp_path / "take.bvh"
    out.write_text("the last good solve\n")
    proc = _start(f"""
        from perfcap.body.c3d import map_to_layout, read_markers
        from perfcap.body.solve import load_solver, solve
        s = load_solver()
        pos, miss = map_to_layout(read_markers({str(long_take)!r}), s.layout)
        solve(s, pos, miss, 120.0, out={str(out)!r}, keep=False)
    """)
    # killed once the BVH has its header and first rows in the partial file, mid-write
    _kill_when(proc, lambda: any(p.stat().st_size > 20000 for p in _partials(tmp_path)))
    assert out.read_text() == "the last good solve\n"
    left = _partials(tmp_path)
    assert len(left) == 1 and left[0].name.startswith(".take.bvh.")
    write_text_atomic(out, "a newer output\n")  # the next write of the same file removes the dead writer's part
    assert _partials(tmp_path) == [] and out.read_text() == "a newer output\n"


def test_killed_batch_resumes_and_every_output_is_whole(tmp_path):
    t = read_markers(shared_path("data", "mocap", "real", "85_02.c3d"))
    takes = []
    for i in range(3):
        p = tmp_path / "day" / f"take{i}.npz"
        p.parent.mkdir(exist_ok=True)
        write_markers(p, MarkerTake(t.names, np.tile(t.positions, (2, 1, 1)), np.tile(t.missing, (2, 1)), t.rate_hz))
        takes.append(str(p))
    out = tmp_path / "solved"
    proc = _start(f"""
        from perfcap.body.batch import solve_batch
        solve_batch({takes!r}, {str(out)!r})
    """)
    _kill_when(proc, lambda: (out / "take0.json").exists() and bool(_partials(out)))
    for bvh in out.glob("[!.]*.bvh"):  # what is there is whole (partial files are hidden: .NAME.PID...)
        assert read_bvh(bvh).motion.shape[0] == 2 * len(t.positions)
    from perfcap.body.batch import solve_batch

    res = solve_batch(takes, out)
    assert [r.status for r in res] == ["skipped", "solved", "solved"]
    assert _partials(out) == []
    for bvh in sorted(out.glob("[!.]*.bvh")):
        assert read_bvh(bvh).motion.shape[0] == 2 * len(t.positions)


def test_killed_data_generation_keeps_whole_shards_and_completes(tmp_path):
    from perfcap.speech import data

    d = tmp_path / "data"
    proc = _start(f"""
        from perfcap.speech import data
        data.generate({str(d)!r}, n_train=12, n_val_per_voice=1, shard_size=3, progress=False)
    """)
    _kill_when(proc, lambda: len(list((d / "train").glob("shard_*.npz"))) >= 1 if (d / "train").exists() else False)
    for shard in (d / "train").glob("shard_*.npz"):
        with np.load(shard) as z:
            assert len(z["audio_off"]) == 4  # three whole utterances
    st = data.generate(d, n_train=12, n_val_per_voice=1, shard_size=3, progress=False)
    assert st["train"] == 12 and len(data.load_split(d, "train")) == 12
    assert _partials(d) == []


def test_killed_speech_training_resumes_from_its_last_checkpoint(tmp_path):
    from perfcap.speech import data
    from perfcap.speech.train import TrainConfig, train

    data.generate(tmp_path / "d", n_train=4, n_val_per_voice=1, shard_size=4, progress=False)
    kw = dict(data=str(tmp_path / "d"), out=str(tmp_path / "run"), batch=2, crop_s=1.0, eval_every=1000,
              ckpt_every=1, widths=(8, 8, 8, 8))
    ck = tmp_path / "run" / "ckpt.pt"
    proc = _start(f"""
        from perfcap.speech.train import TrainConfig, train
        train(TrainConfig(steps=100000, **{kw!r}), progress=False)
    """)
    seen = []

    def checkpointing() -> bool:  # killed while a checkpoint is being written, once the first few exist
        if ck.exists():
            seen.append(ck.stat().st_mtime_ns)
        return len(set(seen)) >= 3 and bool(_partials(ck.parent))

    _kill_when(proc, checkpointing)
    kept = torch.load(ck, weights_only=True)
    assert kept["step"] >= 2
    train(TrainConfig(steps=kept["step"] + 2, **kw), resume=True, progress=False)
    assert torch.load(ck, weights_only=True)["step"] == kept["step"] + 2
    assert _partials(ck.parent) == []


def test_killed_body_training_resumes(tmp_path):
    from perfcap.body.data import prepare_database
    from perfcap.body.train import TrainConfig, train

    root = shared_path("data", "mocap", "bandai-namco", "dataset-1")
    takes = [str(root / f"dataset-1_{m}_normal_001.bvh.gz") for m in ("walk", "kick", "run", "bow")]
    small_db_path = prepare_database(takes, tmp_path / "db.npz", log=None)

    run = tmp_path / "run"
    kw = dict(database=str(small_db_path), out_dir=str(run), batch=32, width=32, blocks=1, lr=3e-3, warmup=5,
              checkpoint_every=2, log_every=2, val_batches=1, norm_batches=2, threads=1, bf16=False,
              val_fraction=0.25)
    proc = _start(f"""
        from perfcap.body.train import TrainConfig, train
        train(TrainConfig(steps=100000, **{kw!r}), progress=False)
    """)
    ck = run / "checkpoint.pt"
    _kill_when(proc, lambda: ck.exists() and bool(_partials(run)))
    step = torch.load(ck, weights_only=True)["step"]  # plain data: loads safely
    assert step >= 2
    train(TrainConfig(steps=step + 4, **kw), progress=False)
    assert torch.load(ck, weights_only=True)["step"] == step + 4
    assert _partials(run) == []


@contextlib.contextmanager
def _tiny_disk(folder: Path, options: str):
    """A tmpfs mounted on ``folder`` (``size=64k`` = a disk that fills; ``ro`` = one that cannot be written)."""
    folder.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(folder)], check=True)
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=True)


def _solve_cli(take: Path, out: Path, capsys) -> tuple[int, str]:
    code = main(["body", "solve", str(take), "-o", str(out), "--fp32"])
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def short_take(tmp_path_factory) -> Path:
    t = read_markers(shared_path("data", "mocap", "real", "85_02.c3d"))
    p = tmp_path_factory.mktemp("short") / "short.npz"
    write_markers(p, MarkerTake(t.names, t.positions[:300], t.missing[:300], t.rate_hz))
    return p


def test_full_disk_is_one_clear_error_and_leaves_nothing(short_take, tmp_path, capsys):
    if os.geteuid() == 0:
        with _tiny_disk(tmp_path / "disk", "size=64k") as disk:
            code, err = _solve_cli(short_take, disk / "take.bvh", capsys)
            assert code == 2 and "No space left on device" in err
            assert list(disk.iterdir()) == []
    else:  # no mount without root: a file size limit makes the same failed write (EFBIG)
        soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
        old = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 << 10, hard))
        try:
            code, err = _solve_cli(short_take, tmp_path / "take.bvh", capsys)
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
            signal.signal(signal.SIGXFSZ, old)
        assert code == 2 and "File too large" in err
        assert not (tmp_path / "take.bvh").exists() and _partials(tmp_path) == []
    assert err.rstrip().splitlines()[-1].startswith("perfcap: error: cannot write ") and "Traceback" not in err


def test_unwritable_output_is_one_clear_error(short_take, tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    code, err = _solve_cli(short_take, blocker / "take.bvh", capsys)  # a folder that is a file
    assert code == 2 and f"perfcap: error: cannot write {blocker / 'take.bvh'}" in err and "Traceback" not in err
    if os.geteuid() == 0:  # root writes through permission bits: a read-only file system stops it
        with _tiny_disk(tmp_path / "ro", "ro") as ro:
            code, err = _solve_cli(short_take, ro / "take.bvh", capsys)
            assert code == 2 and "Read-only file system" in err
    else:
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o555)
        code, err = _solve_cli(short_take, locked / "take.bvh", capsys)
        assert code == 2 and "Permission denied" in err
