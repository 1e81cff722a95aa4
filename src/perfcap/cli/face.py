"""``perfcap face ...``: label, train, track, evaluate. Thin wrappers over :mod:`perfcap.face`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from perfcap.config import REPO_ROOT
from perfcap.errors import PerfcapError

DEFAULT_MODEL = REPO_ROOT / "models" / "face" / "franck.pt"
DEFAULT_LABELS = REPO_ROOT / "models" / "face" / "franck_labels.npz"


def _label(a: argparse.Namespace) -> int:
    from perfcap.face.labeller import run_labeller
    from perfcap.face.labels import save_labels

    lab = run_labeller(a.video, every=a.every, static=a.static, refine=a.refine, start=a.start, stop=a.stop,
                       points=a.points)
    for o in a.output:
        save_labels(lab, o, inputs=[a.video])
    print(f"labelled {len(lab.frames)} frames, {int(lab.found.sum())} with a face -> {', '.join(a.output)}")
    return 0


def _train(a: argparse.Namespace) -> int:
    from perfcap.face.labels import load_labels
    from perfcap.face.model import ModelConfig
    from perfcap.face.train import TrainConfig, export_model, train

    lab = load_labels(a.labels)
    cfg = TrainConfig(steps=a.steps, batch=a.batch, lr=a.lr, augment=not a.no_augment, bf16=not a.fp32,
                      seed=a.seed, threads=a.threads, eval_every=a.eval_every, model=ModelConfig(size=a.size))
    s = train(a.video, lab, a.out, cfg, resume=not a.restart, progress=not a.quiet)
    best = Path(a.out) / "best.pt"
    src = best if best.exists() else Path(a.out) / "ckpt.pt"
    if a.export:
        export_model(src, a.export)
        print(f"exported {src} -> {a.export}")
    print(f"trained {s['steps']} steps in {s['train_time_s']:.0f}s, best val NME {s['best_val_nme']:.4f}; "
          f"checkpoints in {a.out}")
    return 0


def _track(a: argparse.Namespace) -> int:
    from perfcap.face.track import Tracker, write_outputs

    tr = Tracker(a.model, threads=a.threads, smooth=a.smooth, min_score=a.min_score)
    res = tr.track_video(a.video, start=a.start, stop=a.stop, progress=not a.quiet, overlay=a.overlay)
    paths = write_outputs(res, a.output, inputs=[a.video, a.model])
    n, nf = len(res.frames), int(res.found.sum())
    print(f"tracked {n} frames ({nf} found, {n - nf} lost) at {res.fps_processing:.0f} frames/s -> "
          + ", ".join(str(p) for p in paths))
    if nf == 0:
        raise PerfcapError(f"no face found in any frame of {a.video}")
    return 0


def _evaluate(a: argparse.Namespace) -> int:
    from perfcap.face.evaluate import evaluate, format_report

    rep = evaluate(a.video, a.labels, a.model, second_labels=a.second_labels, compare_model=a.compare_model,
                   split=a.split, conditions=not a.no_conditions, threads=a.threads, smooth=a.smooth,
                   bf16=not a.no_bf16)
    print(format_report(rep))
    if a.json:
        from perfcap.anim.io import write_text_atomic

        write_text_atomic(a.json, json.dumps(rep, indent=1) + "\n", inputs=[a.video, a.labels])
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("face", help="facial landmark tracking: label, train, track, evaluate")
    fs = p.add_subparsers(dest="face_cmd", metavar="{label,train,track,evaluate}")
    fs.required = True

    q = fs.add_parser("label", help="label frames with mediapipe face mesh (needs .venv-labeller)")
    q.add_argument("video")
    q.add_argument("-o", "--output", nargs="+", required=True,
                   help="label files: .csv, .csv.gz, .json, .npz, .pts (one frame) or a folder of .pts")
    q.add_argument("--every", type=int, default=1, help="label every N-th frame (default 1)")
    q.add_argument("--start", type=int, default=0)
    q.add_argument("--stop", type=int, default=None)
    q.add_argument("--static", action="store_true", help="detect in every frame, no tracking (2nd labeller)")
    q.add_argument("--refine", action="store_true", help="mediapipe refine_landmarks")
    q.add_argument("--points", default="ibug68", choices=["ibug68", "mesh"])
    q.set_defaults(func=_label)

    q = fs.add_parser("train", help="train the per-actor landmark CNN")
    q.add_argument("video")
    q.add_argument("--labels", required=True, help="label file (.csv/.csv.gz/.json/.npz/.pts folder)")
    q.add_argument("--out", default="runs/face", help="checkpoint folder (resumes from ckpt.pt there)")
    q.add_argument("--steps", type=int, default=6000)
    q.add_argument("--batch", type=int, default=64)
    q.add_argument("--lr", type=float, default=2e-3)
    q.add_argument("--size", type=int, default=96, help="crop side in pixels")
    q.add_argument("--no-augment", action="store_true", help="train without augmentation (for comparison)")
    q.add_argument("--fp32", action="store_true", help="no bfloat16 autocast")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--threads", type=int, default=1)
    q.add_argument("--eval-every", type=int, default=500)
    q.add_argument("--restart", action="store_true", help="ignore an existing checkpoint")
    q.add_argument("--export", help="write the shipped model (fp16) here at the end")
    q.add_argument("--quiet", action="store_true")
    q.set_defaults(func=_train)

    q = fs.add_parser("track", help="track landmarks through a video")
    q.add_argument("video")
    q.add_argument("-o", "--output", required=True, help="landmarks .csv (a .json beside it too) or .json")
    q.add_argument("--model", default=str(DEFAULT_MODEL))
    q.add_argument("--overlay", help="write an overlay video (.mp4)")
    q.add_argument("--smooth", type=float, default=1.0, help="one-euro filter strength (0: off, default 1)")
    q.add_argument("--min-score", type=float, default=0.5, help="face score below this marks a frame lost")
    q.add_argument("--start", type=int, default=0)
    q.add_argument("--stop", type=int, default=None)
    q.add_argument("--threads", type=int, default=1)
    q.add_argument("--quiet", action="store_true")
    q.set_defaults(func=_track)

    q = fs.add_parser("evaluate", help="NME, failure rate, jitter, speed, robustness on the test split")
    q.add_argument("video")
    q.add_argument("--labels", default=str(DEFAULT_LABELS))
    q.add_argument("--model", default=str(DEFAULT_MODEL))
    q.add_argument("--second-labels", help="a second labeller's labels: reported as the labeller floor")
    q.add_argument("--compare-model", help="a second model (e.g. trained without augmentation)")
    q.add_argument("--split", default="test", choices=["train", "val", "test"])
    q.add_argument("--no-conditions", action="store_true", help="skip the darker/blurred/... robustness runs")
    q.add_argument("--smooth", type=float, default=1.0)
    q.add_argument("--threads", type=int, default=1)
    q.add_argument("--no-bf16", action="store_true", help="skip the bf16-inference comparison run")
    q.add_argument("--json", help="also write the report as JSON")
    q.set_defaults(func=_evaluate)
