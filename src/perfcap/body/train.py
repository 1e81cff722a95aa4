"""Training the solver: one loop, a config you can read whole, checkpoints that survive a kill.

Run ``perfcap body train --config FILE`` (single process) or
``torchrun --nproc_per_node N -m perfcap.body.train --config FILE`` (data-parallel, gloo on CPU, nccl on GPU).

Repeatability: the data stream is reseeded at the start of every checkpoint segment from
``(seed, rank, segment)``, so a run resumed from a checkpoint continues exactly as if never stopped.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import operator
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from perfcap.anim.io import atomic_path
from perfcap.body.data import Database, NoiseConfig, Stream, load_database, split_groups, split_takes
from perfcap.body.layout import read_layout
from perfcap.body.model import ModelConfig, Solver
from perfcap.body.synth import ConfigNoise, ProportionNoise
from perfcap.config import REPO_ROOT
from perfcap.errors import PerfcapError
from perfcap.modelfile import load_checkpoint, plain


@dataclass
class Run:
    """What the body trainings share: the data and its split, the schedule :func:`lr_at` reads,
    checkpoints, logging, validation, precision and threads."""

    database: str = "cache/bandai.npz"  # from 'perfcap body prepare'
    out_dir: str = "runs/body"
    steps: int = 20000
    lr: float = 1e-3
    lr_min: float = 2e-5
    warmup: int = 500
    bf16: bool = True
    seed: int = 0
    val_fraction: float = 0.05
    # > 0: whole groups of near-duplicate takes held out for validation and for test (split_groups);
    # 0: the older random split of takes (split_takes), validation only.
    test_fraction: float = 0.0
    checkpoint_every: int = 1000
    log_every: int = 50
    val_batches: int = 8
    threads: int = 0  # torch threads per process, 0: leave as is

    @classmethod
    def load(cls, path: str | os.PathLike):
        """The config of a TOML file of this class's keys."""
        from perfcap.anim.io import read_document, settings_from

        return settings_from(cls, read_document(path, "a TOML training config"), str(path))


@dataclass
class TrainConfig(Run):
    layout: str = ""  # empty: the default layout
    batch: int = 256
    weight_decay: float = 1e-5  # L2 regularization of the weights (Adam's weight_decay adds it to the grad)
    amsgrad: bool = True
    width: int = 2048
    blocks: int = 2
    rot_weight_cm: float = 10.0  # cm of position error that one unit of rotation-matrix error costs
    joint_weights: dict = field(default_factory=dict)  # joint name -> loss weight (default 1)
    norm_batches: int = 64
    # Training distribution of actors and marker placements (see perfcap.body.synth); wider than the
    # defaults makes the solver hold on other studios' placements and actors.
    build_sigma: float = 0.10
    segment_sigma_cm: float = 1.0
    marker_sigma_cm: float = 1.0
    height_sigma: float = 0.07
    group_sigma: float = 0.04
    # The configuration the network is given is the true one moved by up to this fraction of an
    # independent draw's deviation (uniform per sample): a solve has only the configuration it found on
    # the take, not the true one (0: always the true one).
    config_input_noise: float = 0.0
    # Start from this checkpoint's weights and normalization (fine-tuning); empty: from scratch.
    init: str = ""
    # The second pass of a solve: a configuration-network checkpoint (perfcap.body.train_config_net)
    # and the model file of the first pass it reads; each batch is then config_sets actors whose given
    # configuration is the one that network estimates from 64 of their frames; with config_net_share < 1
    # the other actors are given the true one moved by up to config_input_noise (as without it).
    config_net: str = ""
    first_pass: str = ""
    config_sets: int = 32
    config_net_share: float = 1.0


def _resolve(path: str) -> Path:
    p = Path(path)
    return p if p.is_absolute() or p.exists() else REPO_ROOT / p


def make_stream(cfg: TrainConfig, db: Database, frames: np.ndarray, seed: int) -> Stream:
    layout = read_layout(_resolve(cfg.layout) if cfg.layout else None)
    noise = NoiseConfig(config=ConfigNoise(cfg.build_sigma, cfg.segment_sigma_cm, cfg.marker_sigma_cm),
                        proportions=ProportionNoise(cfg.height_sigma, cfg.group_sigma),
                        config_input=cfg.config_input_noise)
    return Stream(db, layout, frames=frames, batch=cfg.batch, seed=seed, noise=noise)


def solved_joints(db: Database) -> list[int]:
    """Joints the network predicts: all but a static top root (an identity joint above the hips)."""
    return [j for j in range(db.skeleton.num_joints) if j != 0 or db.root_joint == 0]


def batch_tensors(batch: dict, joints: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
    x = Solver.pack_input(batch["markers"], batch["visible"], batch["config"])
    y = Solver.pack_output(batch["joint_rot"][:, joints], batch["joint_pos"][:, joints])
    return x, y


def loss_fn(pred_rot, pred_pos, rot, pos, joint_w: torch.Tensor, rot_weight_cm: float) -> torch.Tensor:
    """Per-joint weighted L1 on denormalized transforms (cm, and rotation entries scaled to cm)."""
    e = (pred_pos - pos).abs().sum(-1) + rot_weight_cm * (pred_rot - rot).abs().sum((-1, -2))
    return (e * joint_w).mean()


def lr_at(cfg: TrainConfig, step: int) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * min(t, 1.0)))


@torch.no_grad()
def evaluate_stream(model: Solver, stream: Stream, joints: list[int], batches: int) -> dict:
    """Mean joint position error (mm) and rotation error (deg) on stream batches."""
    pos_err, rot_err = [], []
    for _ in range(batches):
        b = stream.sample()
        rot, pos = model.solve(b["markers"], b["visible"], b["config"])
        pos_err.append((pos - b["joint_pos"][:, joints]).norm(dim=-1).flatten() * 10.0)
        u, _, vt = torch.linalg.svd(rot)
        r = u @ vt
        tr = (r * b["joint_rot"][:, joints]).sum((-1, -2))
        rot_err.append(torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1, 1))).flatten())
    p, r = torch.cat(pos_err), torch.cat(rot_err)
    return {"val_pos_mm": float(p.mean()), "val_rot_deg": float(r.mean()),
            "val_pos_p99_mm": float(p.quantile(0.99)), "val_rot_p99_deg": float(r.quantile(0.99))}


def marker_distance_ranges(stream: Stream, batches: int) -> tuple[np.ndarray, np.ndarray]:
    """Min and max pairwise distance ``[M, M]`` (cm) between clean markers seen in training."""
    lo, hi = None, None
    for _ in range(batches):
        c = stream.sample()["clean"]
        d = torch.cdist(c, c)
        lo = d.amin(0) if lo is None else torch.minimum(lo, d.amin(0))
        hi = d.amax(0) if hi is None else torch.maximum(hi, d.amax(0))
    return lo.numpy(), hi.numpy()


def save_checkpoint(path: Path, model: Solver, opt, step: int, cfg: TrainConfig, extra: dict) -> None:
    with atomic_path(path) as tmp:
        torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": step, "cfg": asdict(cfg),
                    "model_cfg": model.config_dict(), **plain(extra)}, tmp)  # plain: loads with weights_only


def export_model(checkpoint: str | os.PathLike, out: str | os.PathLike, half: bool = True,
                 config_net: str | os.PathLike | None = None, first_pass: str | os.PathLike | None = None) -> Path:
    """A shipped model: weights (float16 by default) and everything ``solve`` needs, in one file of
    tensors and plain data only (:func:`plain`), so it loads with ``weights_only=True``. ``config_net``:
    a configuration-network checkpoint (:mod:`perfcap.body.train_config_net`), carried in the same file
    with ``first_pass``, the model file of the solver whose first pass it was trained on (when that is
    not this one)."""
    def weights(state: dict) -> dict:
        return {k: (v.half() if half and v.is_floating_point() and not k.startswith(("x_", "y_")) else v)
                for k, v in state.items()}

    ck = load_checkpoint(checkpoint, "a perfcap body training checkpoint")
    keep = ("model_cfg", "cfg", "step", "layout_json", "skeleton", "reference", "solved_joints",
            "dist_lo", "dist_hi", "metrics")
    doc = {"model": weights(ck["model"]), **{k: plain(ck[k]) for k in keep if k in ck}}
    if config_net is not None:
        net = load_checkpoint(config_net, "a configuration-network checkpoint")
        doc.update(config_net=weights(net["model"]), config_net_cfg=plain(net["model_cfg"]),
                   config_net_train=plain({"cfg": net["cfg"], "step": net["step"], "metrics": net["metrics"]}))
    if first_pass is not None:
        first = load_checkpoint(first_pass, "a perfcap body model")
        if first.get("model_cfg") != doc.get("model_cfg"):
            raise PerfcapError(f"{first_pass}: a first pass of another shape than {checkpoint}")
        doc["first_pass"] = weights(first["model"])
    with atomic_path(out) as tmp:
        torch.save(doc, tmp)
    return Path(out)


def train(cfg: TrainConfig, progress: bool = True, stop_after: int | None = None) -> dict:
    """Train (or resume) according to ``cfg``; returns the last metrics. Works under torchrun.

    ``stop_after``: stop abruptly after that many steps of this call, saving nothing more (a kill, for tests).
    """
    ddp = "RANK" in os.environ and "WORLD_SIZE" in os.environ
    if ddp:
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        rank, world = dist.get_rank(), dist.get_world_size()
    else:
        rank, world = 0, 1
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out_dir = _resolve(cfg.out_dir) if not Path(cfg.out_dir).is_absolute() else Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ck_path = out_dir / "checkpoint.pt"

    db = load_database(_resolve(cfg.database))
    train_frames, val_frames = (split_takes(db, cfg.val_fraction, seed=cfg.seed) if cfg.test_fraction <= 0 else
                                operator.itemgetter("train", "val")(split_groups(db, cfg.val_fraction,
                                                                                  cfg.test_fraction, cfg.seed)))
    if len(train_frames) == 0 or len(val_frames) == 0:
        raise PerfcapError(f"{cfg.database}: {len(db.take_names)} take(s) are too few to train on some and hold "
                           f"out {cfg.val_fraction:g} of them for validation: prepare a database of more takes")
    stream = make_stream(cfg, db, train_frames, seed=cfg.seed)
    joints = solved_joints(db)
    layout = stream.layout
    mcfg = ModelConfig(num_markers=layout.num_markers, num_influences=layout.joints.shape[1],
                       num_joints=len(joints), width=cfg.width, blocks=cfg.blocks)
    torch.manual_seed(cfg.seed)
    model = Solver(mcfg)
    # Normalization from the stream (same on every rank: same seed).
    xs, ys = zip(*(batch_tensors(stream.sample(), joints) for _ in range(cfg.norm_batches)))
    model.set_normalization(torch.cat(xs), torch.cat(ys))
    dist_lo, dist_hi = marker_distance_ranges(stream, cfg.norm_batches)
    if cfg.init and not ck_path.exists():
        start = load_checkpoint(_resolve(cfg.init), "a perfcap body checkpoint or model")
        if start.get("model_cfg") != model.config_dict():
            raise PerfcapError(f"{cfg.init}: a model of another shape ({start.get('model_cfg')}); this config makes "
                               f"{model.config_dict()}")
        model.load_state_dict({k: v.float() for k, v in start["model"].items()})
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, amsgrad=cfg.amsgrad)
    step = 0
    if ck_path.exists():
        ck = load_checkpoint(ck_path, "a perfcap body training checkpoint")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        step = int(ck["step"])
        if rank == 0:
            print(f"resumed from {ck_path} at step {step}", file=sys.stderr)
    net = torch.nn.parallel.DistributedDataParallel(model) if ddp else model
    sample = stream.sample
    if cfg.config_net:
        from perfcap.body.train_config_net import found_config_sampler

        sample = found_config_sampler(stream, cfg)
    joint_w = torch.tensor([float(cfg.joint_weights.get(db.skeleton.names[j], 1.0)) for j in joints])
    val_stream = make_stream(cfg, db, val_frames, seed=10_000 + cfg.seed)
    extra = {"layout_json": layout.to_json(), "reference": stream.reference.to_dict(), "solved_joints": joints,
             "skeleton": {"names": db.skeleton.names, "parents": db.skeleton.parents.tolist(),
                          "offsets": db.skeleton.offsets.tolist(), "root_joint": db.root_joint},
             "dist_lo": dist_lo, "dist_hi": dist_hi}

    log_path = out_dir / "metrics.csv"
    log_f = open(log_path, "a", newline="") if rank == 0 else None
    writer = csv.writer(log_f) if log_f else None
    if writer and log_path.stat().st_size == 0:
        writer.writerow(["step", "loss", "lr", "samples_per_s", "val_pos_mm", "val_rot_deg", "wall_s"])
    bar = None
    if progress and rank == 0:
        from tqdm import tqdm
        bar = tqdm(total=cfg.steps, initial=step, desc="train", unit="step", dynamic_ncols=True)
    metrics: dict = {}
    t_start = time.time()
    t_log, n_log, loss_acc = time.time(), 0, 0.0
    first_step = step
    while step < cfg.steps:
        if stop_after is not None and step - first_step >= stop_after:
            break
        if step % cfg.checkpoint_every == 0:
            seg_seed = cfg.seed * 1_000_003 + rank * 7919 + step // cfg.checkpoint_every
            stream.gen.manual_seed(seg_seed)
            stream.rng = np.random.default_rng(seg_seed)
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg, step)
        b = sample()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
            y_n = net(Solver.pack_input(b["markers"], b["visible"], b["config"]))
        pr, pp = model.denormalize(y_n)
        loss = loss_fn(pr, pp, b["joint_rot"][:, joints], b["joint_pos"][:, joints], joint_w, cfg.rot_weight_cm)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        loss_acc += loss.item()
        n_log += 1
        if bar:
            bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            rate = n_log * cfg.batch * world / max(time.time() - t_log, 1e-9)
            metrics = {"step": step, "loss": loss_acc / n_log, "lr": lr_at(cfg, step - 1), "samples_per_s": rate}
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                model.eval()
                val_stream.gen.manual_seed(12345)
                val_stream.rng = np.random.default_rng(12345)
                metrics.update(evaluate_stream(model, val_stream, joints, cfg.val_batches))
                model.train()
            if bar:
                bar.set_postfix(loss=f"{metrics['loss']:.3f}", rate=f"{rate:.0f}/s",
                                **({"val_mm": f"{metrics['val_pos_mm']:.1f}"} if "val_pos_mm" in metrics else {}))
            if writer:
                writer.writerow([step, f"{metrics['loss']:.5f}", f"{metrics['lr']:.3g}", f"{rate:.0f}",
                                 f"{metrics.get('val_pos_mm', '')}", f"{metrics.get('val_rot_deg', '')}",
                                 f"{time.time() - t_start:.1f}"])
                log_f.flush()
            t_log, n_log, loss_acc = time.time(), 0, 0.0
        if rank == 0 and (step % cfg.checkpoint_every == 0 or step == cfg.steps):
            save_checkpoint(ck_path, model, opt, step, cfg, {**extra, "metrics": metrics})
    if bar:
        bar.close()
    if log_f:
        log_f.close()
    if ddp:
        dist.barrier()
        dist.destroy_process_group()
    return metrics


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="perfcap body train")
    ap.add_argument("--config", required=True, help="TOML file with TrainConfig keys")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    try:
        m = train(TrainConfig.load(args.config), progress=not args.no_progress)
    except PerfcapError as e:
        print(f"perfcap: error: {e}", file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(m))
    return 0


if __name__ == "__main__":
    sys.exit(main())
