import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from perfcap.body.train import TrainConfig, export_model, train
from perfcap.errors import PerfcapError


def _cfg(db, out, **kw) -> TrainConfig:
    base = dict(database=str(db), out_dir=str(out), steps=40, batch=64, width=64, blocks=1, lr=3e-3, warmup=5,
                checkpoint_every=10, log_every=10, val_batches=1, norm_batches=4, threads=1, bf16=False,
                val_fraction=0.25)
    base.update(kw)
    return TrainConfig(**base)


def test_training_learns_and_logs(small_db_path, tmp_path):
    cfg = _cfg(small_db_path, tmp_path / "run", steps=120, checkpoint_every=40)
    train(cfg, progress=False)
    rows = (tmp_path / "run" / "metrics.csv").read_text().strip().splitlines()
    assert rows[0].startswith("step,loss")
    losses = [float(r.split(",")[1]) for r in rows[1:]]
    assert losses[-1] < 0.7 * losses[0]
    assert (tmp_path / "run" / "checkpoint.pt").exists()
    out = export_model(tmp_path / "run" / "checkpoint.pt", tmp_path / "model.pt")
    ck = torch.load(out, weights_only=True)
    assert ck["model"]["inp.weight"].dtype == torch.float16
    assert ck["step"] == 120


def test_resume_after_kill_matches_uninterrupted(small_db_path, tmp_path):
    straight = _cfg(small_db_path, tmp_path / "a")
    train(straight, progress=False)
    killed = _cfg(small_db_path, tmp_path / "b")
    train(killed, progress=False, stop_after=25)  # killed at step 25: the step-20 checkpoint survives
    assert torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["step"] == 20
    train(killed, progress=False)  # resumes at 20, loses at most checkpoint_every steps
    a = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=0)


def test_ddp_two_processes_gloo(small_db_path, tmp_path):
    cfg = tmp_path / "ddp.toml"
    cfg.write_text(
        f'database = "{small_db_path}"\nout_dir = "{tmp_path / "ddp"}"\nsteps = 12\nbatch = 32\nwidth = 32\n'
        'blocks = 1\ncheckpoint_every = 6\nlog_every = 6\nval_batches = 1\nnorm_batches = 2\nthreads = 1\n'
        'bf16 = false\nval_fraction = 0.25\n')
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    torchrun = Path(sys.executable).with_name("torchrun")
    r = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node", "2", "-m", "perfcap.body.train",
                        "--config", str(cfg), "--no-progress"], capture_output=True, text=True, env=env, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    metrics = json.loads(r.stdout.strip().splitlines()[-1])
    assert metrics["step"] == 12
    assert torch.load(tmp_path / "ddp" / "checkpoint.pt", weights_only=True)["step"] == 12


def test_bad_config_is_a_clear_error(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("stepz = 3\n")
    with pytest.raises(PerfcapError, match="unknown settings stepz"):
        TrainConfig.load(p)
    p.write_text("steps = \"many\"\n")
    with pytest.raises(PerfcapError, match="steps must be int"):
        TrainConfig.load(p)
    with pytest.raises(PerfcapError, match="missing.toml: no such file"):
        TrainConfig.load(tmp_path / "missing.toml")


def test_fine_tuning_starts_from_the_given_weights(small_db_path, tmp_path):
    train(_cfg(small_db_path, tmp_path / "a", steps=20), progress=False)
    tuned = _cfg(small_db_path, tmp_path / "b", steps=1, lr=0.0, lr_min=0.0, init=str(tmp_path / "a" / "checkpoint.pt"),
                 config_input_noise=0.5)
    train(tuned, progress=False)
    a = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=0)  # lr 0: still the start's weights
    with pytest.raises(PerfcapError, match="another shape"):
        train(_cfg(small_db_path, tmp_path / "c", width=32, init=str(tmp_path / "a" / "checkpoint.pt")), progress=False)
