"""Training the configuration network (:mod:`perfcap.body.config_net`) on the solver's stream.

``python -m perfcap.body.train_config_net --config configs/body_config_net.toml``; resumes from its
checkpoint after a kill (the stream is reseeded per checkpoint segment, as in :mod:`perfcap.body.train`).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from perfcap.anim.io import atomic_path
from perfcap.body.config_net import ConfigNet, ConfigNetConfig, frame_features
from perfcap.body.solve import all_joints, load_solver, remove_outliers, run_network
from perfcap.body.data import load_database, split_groups
from perfcap.body.frame import fit_frame
from perfcap.body.train import Run, TrainConfig, _resolve, lr_at, make_stream
from perfcap.errors import PerfcapError
from perfcap.modelfile import build_model, load_checkpoint, plain


@dataclass
class ConfigNetTrainConfig(Run):
    solver: str = ""  # the solver whose first pass the features come from (empty: the shipped one)
    out_dir: str = "runs/body-config-net"
    steps: int = 6000
    sets: int = 32  # actors per batch
    frames: int = 64  # frames of one take per actor
    warmup: int = 200
    width: int = 512
    frame_layers: int = 3
    head_layers: int = 2
    test_fraction: float = 0.05  # seed, val_fraction and this: the solver's split (the same held-out takes)
    checkpoint_every: int = 500
    log_every: int = 100


class Batches:
    """Training sets through the shipped solver's first pass: packed features ``[S, N, in_dim]`` and the
    true change from the mean ``[S, M*K*3]`` cm (0 where unused)."""

    def __init__(self, stream, solver, cfg: ConfigNetTrainConfig):
        self.stream, self.solver, self.cfg = stream, solver, cfg
        lay = stream.layout
        self.mu = torch.as_tensor(lay.offsets, dtype=torch.float32)
        self.used = torch.as_tensor(lay.weights > 0)[None, :, :, None]
        self.joints = torch.as_tensor(lay.joints)
        self.weights = torch.as_tensor(lay.weights, dtype=torch.float32)
        self.mean_in = self.weights[..., None] * self.mu  # the first pass is given the mean, pre-weighted

    def __call__(self) -> tuple[torch.Tensor, torch.Tensor]:
        feats, target, _ = self.with_sets()
        return feats, target

    @torch.no_grad()
    def with_sets(self) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """:meth:`__call__`, and the stream's sets (:meth:`perfcap.body.data.Stream.sample_sets`)."""
        cfg, solver = self.cfg, self.solver
        b = self.stream.sample_sets(cfg.sets, cfg.frames)
        x, vis = b["markers"].reshape(-1, *b["markers"].shape[2:]), b["visible"].reshape(-1, b["visible"].shape[-1])
        # The solve's outlier test runs before its first pass; the features see what it keeps.
        inl = remove_outliers(x, vis > 0, solver.dist_lo, solver.dist_hi)
        x = x * inl[..., None]
        rot, pos = all_joints(solver, *run_network(solver, x, inl, self.mean_in, chunk=len(x), bf16=cfg.bf16,
                                                   first=True))
        feats = frame_features(x, inl.float(), rot, pos, self.joints, self.weights, self.mu[:, 0])
        target = ((b["config"] - self.mu) * self.used).reshape(cfg.sets, -1)
        return feats.reshape(cfg.sets, cfg.frames, -1), target, b


class FoundConfigBatches:
    """Solver training batches (as :meth:`perfcap.body.data.Stream.sample`) whose configuration is the
    one a solve finds: each set's offsets estimated by ``net`` from its frames through the first pass,
    the local frame refitted with them, as the solve's second pass has it; ``per_set`` frames of each
    set are the batch (``sets * per_set`` frames). With ``share < 1`` the other sets are given the true
    configuration moved by up to ``moved`` times an independent draw's deviation (as
    ``TrainConfig.config_input_noise``): the solver keeps seeing errors unlike the network's."""

    def __init__(self, batches: Batches, net: ConfigNet, per_set: int, share: float = 1.0, moved: float = 0.0):
        self.batches, self.net, self.per_set, self.share, self.moved = batches, net, per_set, share, moved

    @torch.no_grad()
    def __call__(self) -> dict[str, torch.Tensor]:
        feats, _, b = self.batches.with_sets()
        st, bt = self.batches.stream, self.batches
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bt.cfg.bf16):
            found = (bt.mu + self.net.estimate(feats)) * bt.used  # [S, M, K, 3]
        s, n = b["visible"].shape[:2]
        if self.share < 1.0:
            moved = st.moved_config(b["config"], self.moved)
            found = torch.where(torch.rand(s, 1, 1, 1, generator=st.gen) < self.share, found, moved)
        pick = (torch.arange(s)[:, None] * n + torch.arange(self.per_set)[None]).reshape(-1)
        w = {k: v[pick] for k, v in b["world"].items() if isinstance(v, torch.Tensor)}
        w["config"] = found.repeat_interleave(self.per_set, 0)
        ref = st.frame_reference(w["scale"][:, st.ref_joint], w["config"])
        w["frame_rot"], w["frame_t"], _ = fit_frame(w["markers"][:, st.torso], w["visible"][:, st.torso], ref)
        return st.in_local_frame(w)


def found_config_sampler(stream, cfg) -> FoundConfigBatches:
    """The sampler of a :class:`perfcap.body.train.TrainConfig` with ``config_net`` set."""
    if cfg.batch % cfg.config_sets:
        raise PerfcapError(f"batch {cfg.batch} is not a multiple of config_sets {cfg.config_sets}")
    ck = load_checkpoint(_resolve(cfg.config_net), "a configuration-network checkpoint")
    net = build_model(lambda: ConfigNet(ConfigNetConfig(**ck["model_cfg"])), ck["model"], Path(cfg.config_net),
                      "a configuration-network checkpoint")
    first = load_solver(_resolve(cfg.first_pass) if cfg.first_pass else None)
    sets_cfg = ConfigNetTrainConfig(sets=cfg.config_sets, frames=int(ck["cfg"]["frames"]), bf16=cfg.bf16)
    return FoundConfigBatches(Batches(stream, first, sets_cfg), net, cfg.batch // cfg.config_sets,
                              cfg.config_net_share, cfg.config_input_noise)


@torch.no_grad()
def validate(model: ConfigNet, batches: Batches, cfg: ConfigNetTrainConfig) -> dict:
    """Rms per axis (cm) of the estimate's error, and of the mean configuration's (the prior)."""
    batches.stream.gen.manual_seed(12345)
    batches.stream.rng = np.random.default_rng(12345)
    err, prior, base = [], [], []
    for _ in range(cfg.val_batches):
        x, y = batches()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
            pred = model.estimate(x).reshape(len(x), -1)
        used = y.abs().sum(0) > 0
        err.append((pred - y)[:, used])
        prior.append(y[:, used])
        base.append((model.base(x) - y)[:, used])
    rms = lambda e: float(torch.cat(e).pow(2).mean().sqrt())  # noqa: E731
    return {"val_rms_cm": rms(err), "base_rms_cm": rms(base), "prior_rms_cm": rms(prior)}


def train(cfg: ConfigNetTrainConfig, progress: bool = True) -> dict:
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out_dir = _resolve(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ck_path = out_dir / "checkpoint.pt"
    db = load_database(_resolve(cfg.database))
    split = split_groups(db, cfg.val_fraction, cfg.test_fraction, cfg.seed)
    noise_cfg = TrainConfig(database=cfg.database)  # the solver's training distribution of actors
    stream = make_stream(noise_cfg, db, split["train"], seed=cfg.seed)
    val_stream = make_stream(noise_cfg, db, split["val"], seed=10_000 + cfg.seed)
    lay = stream.layout
    solver = load_solver(cfg.solver or None)  # in eval mode
    train_b, val_b = Batches(stream, solver, cfg), Batches(val_stream, solver, cfg)
    torch.manual_seed(cfg.seed)
    model = ConfigNet(ConfigNetConfig(lay.num_markers, lay.joints.shape[1], cfg.width, cfg.frame_layers,
                                      cfg.head_layers))
    xs, ys = zip(*(train_b() for _ in range(8)))
    model.set_normalization(torch.cat(xs), torch.cat(ys))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    step = 0
    if ck_path.exists():
        ck = load_checkpoint(ck_path, "a configuration-network checkpoint")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        step = int(ck["step"])
    log_f = open(out_dir / "metrics.csv", "a", newline="")
    writer = csv.writer(log_f)
    metrics: dict = {}
    t0, loss_acc, n_acc = time.time(), 0.0, 0
    while step < cfg.steps:
        if step % cfg.checkpoint_every == 0:
            seg = cfg.seed * 1_000_003 + step // cfg.checkpoint_every
            stream.gen.manual_seed(seg)
            stream.rng = np.random.default_rng(seg)
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg, step)
        x, y = train_b()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
            pred = model(x)
        loss = (pred.float() - (y - model.base(x)) / model.y_std).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        loss_acc, n_acc = loss_acc + loss.item(), n_acc + 1
        if step % cfg.log_every == 0 or step == cfg.steps:
            metrics = {"step": step, "loss": loss_acc / n_acc, "wall_s": round(time.time() - t0, 1)}
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                model.eval()
                metrics.update(validate(model, val_b, cfg))
                model.train()
                with atomic_path(ck_path) as tmp:
                    torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": step,
                                "cfg": asdict(cfg), "model_cfg": model.config_dict(),
                                "metrics": plain(metrics)}, tmp)
            writer.writerow([json.dumps(metrics)])
            log_f.flush()
            if progress:
                print(json.dumps(metrics), flush=True)
            loss_acc, n_acc = 0.0, 0
    log_f.close()
    return metrics


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m perfcap.body.train_config_net")
    ap.add_argument("--config", help="TOML file with ConfigNetTrainConfig keys (default: the defaults)")
    args = ap.parse_args(argv)
    try:
        train(ConfigNetTrainConfig.load(args.config) if args.config else ConfigNetTrainConfig())
    except PerfcapError as e:
        print(f"perfcap: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
