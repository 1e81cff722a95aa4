"""``perfcap face ...``: label, train, track, evaluate. Thin wrappers over :mod:`perfcap.face`."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from perfcap.cli.common import (JSON, add_fp32, add_max_frames, add_output, add_report, add_threads, check_suffix,
                                commands, hidden, positive, require_file, require_path, use_bf16)
from perfcap.config import REPO_ROOT
from perfcap.errors import PerfcapError

DEFAULT_MODEL = REPO_ROOT / "models" / "face" / "franck.pt"
DEFAULT_LABELS = REPO_ROOT / "models" / "face" / "franck_labels.npz"
LABEL_SUFFIXES = (".csv", ".csv.gz", ".json", ".npz", ".pts")
OVERLAY_SUFFIXES = (".mp4", ".mov", ".mkv")
LABELS_HELP = "label file (.csv, .csv.gz, .json, .npz) or a folder of .pts"


def _stop(a: argparse.Namespace) -> int | None:
    """The end frame (exclusive) from ``--start`` and ``--max-frames`` (or the old ``--stop``)."""
    positive("--max-frames", a.max_frames)
    if a.stop is not None:
        if a.max_frames is not None:
            raise PerfcapError("give --max-frames (or the old --stop), not both")
        return a.stop
    return None if a.max_frames is None else a.start + a.max_frames


def _label_output(o: str) -> None:
    if o.endswith(os.sep) or Path(o).is_dir() or not Path(o).suffix:
        return  # a folder of .pts files
    check_suffix(o, LABEL_SUFFIXES, "or a folder of .pts")


def _label(a: argparse.Namespace) -> int:
    from perfcap.face.labeller import run_labeller
    from perfcap.face.labels import save_labels

    require_file(a.video)
    for o in a.output:
        _label_output(o)
    lab = run_labeller(a.video, every=a.every, static=a.static, refine=a.refine, start=a.start, stop=_stop(a),
                       points=a.points)
    for o in a.output:
        save_labels(lab, o, inputs=[a.video])
    print(f"labelled {len(lab.frames)} frames, {int(lab.found.sum())} with a face -> {', '.join(a.output)}")
    return 0


def _train(a: argparse.Namespace) -> int:
    from perfcap.face.labels import load_labels
    from perfcap.face.model import ModelConfig
    from perfcap.face.train import TrainConfig, export_model, train

    require_file(a.video)
    require_path(a.labels)
    if a.export:
        check_suffix(a.export, (".pt",))
    lab = load_labels(a.labels)
    cfg = TrainConfig(steps=a.steps, batch=a.batch, lr=a.lr, augment=not a.no_augment, bf16=use_bf16(a.fp32),
                      seed=a.seed, threads=a.threads, eval_every=a.eval_every, model=ModelConfig(size=a.size))
    s = train(a.video, lab, a.output, cfg, resume=not a.restart, progress=not a.quiet)
    best = Path(a.output) / "best.pt"
    src = best if best.exists() else Path(a.output) / "ckpt.pt"
    if a.export:
        export_model(src, a.export)
        print(f"exported {src} -> {a.export}")
    print(f"trained {s['steps']} steps in {s['train_time_s']:.0f}s, best val NME {s['best_val_nme']:.4f}; "
          f"checkpoints in {a.output}")
    return 0


def _track(a: argparse.Namespace) -> int:
    from perfcap.face.track import Tracker, write_outputs

    require_file(a.video)
    require_file(a.model)
    check_suffix(a.output, (".csv", ".json"))
    if a.overlay:
        check_suffix(a.overlay, OVERLAY_SUFFIXES)
    stop = _stop(a)
    tr = Tracker(a.model, threads=a.threads, smooth=a.smooth, min_score=a.min_score)
    res = tr.track_video(a.video, start=a.start, stop=stop, progress=not a.quiet, overlay=a.overlay)
    paths = write_outputs(res, a.output, inputs=[a.video, a.model])
    n, nf = len(res.frames), int(res.found.sum())
    print(f"tracked {n} frames ({nf} found, {n - nf} lost) at {res.fps_processing:.0f} frames/s -> "
          + ", ".join(str(p) for p in paths))
    if nf == 0:
        raise PerfcapError(f"no face found in any frame of {a.video}")
    return 0


def _evaluate(a: argparse.Namespace) -> int:
    from perfcap.face.evaluate import evaluate, format_report

    require_file(a.video)
    require_path(a.labels)
    require_file(a.model)
    if a.second_labels:
        require_path(a.second_labels)
    if a.compare_model:
        require_file(a.compare_model)
    if a.report:
        check_suffix(a.report, JSON)
    rep = evaluate(a.video, a.labels, a.model, second_labels=a.second_labels, compare_model=a.compare_model,
                   split=a.split, conditions=not a.no_conditions, threads=a.threads, smooth=a.smooth,
                   bf16=use_bf16(a.fp32))
    print(format_report(rep))
    if a.report:
        from perfcap.anim.io import write_text_atomic

        write_text_atomic(a.report, json.dumps(rep, indent=1) + "\n", inputs=[a.video, a.labels])
        print(f"wrote {a.report}")
    return 0


def _range_args(q: argparse.ArgumentParser) -> None:
    q.add_argument("--start", type=int, default=0, help="first frame")
    add_max_frames(q, "at most this many frames from --start (default: to the end)")
    hidden(q, "--stop", type=int, default=None)  # the old spelling: the end frame (exclusive)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("face", help="facial landmark tracking: label, train, track, evaluate")
    fs = commands(p, "face_cmd")

    q = fs.add_parser("label", help="label frames with mediapipe face mesh (needs .venv-labeller)")
    q.add_argument("video", help="the video to label")
    add_output(q, "label files: .csv, .csv.gz, .json, .npz, .pts (one frame) or a folder of .pts", nargs="+",
               required=True)
    q.add_argument("--every", type=int, default=1, help="label every N-th frame")
    _range_args(q)
    q.add_argument("--static", action="store_true", help="detect in every frame, no tracking (2nd labeller)")
    q.add_argument("--refine", action="store_true", help="mediapipe refine_landmarks")
    q.add_argument("--points", default="ibug68", choices=["ibug68", "mesh"],
                   help="landmark set: the 68 iBUG points or all 468 of the mesh")
    q.set_defaults(func=_label)

    q = fs.add_parser("train", help="train the per-actor landmark CNN")
    q.add_argument("video", help="the actor's video")
    q.add_argument("--labels", required=True, help=LABELS_HELP)
    add_output(q, "checkpoint folder (resumes from ckpt.pt there)", default="runs/face", metavar="FOLDER")
    q.add_argument("--steps", type=int, default=6000, help="training steps")
    q.add_argument("--batch", type=int, default=64, help="crops per step")
    q.add_argument("--lr", type=float, default=2e-3, help="peak learning rate")
    q.add_argument("--size", type=int, default=96, help="crop side in pixels")
    q.add_argument("--no-augment", action="store_true", help="train without augmentation (for comparison)")
    add_fp32(q, "train in float32 (default: bfloat16 autocast where the CPU has AMX, else float32)")
    q.add_argument("--seed", type=int, default=0, help="initialisation and training draws")
    add_threads(q)
    q.add_argument("--eval-every", type=int, default=500, help="validate (and keep the best) every N steps")
    q.add_argument("--restart", action="store_true", help="ignore an existing checkpoint")
    q.add_argument("--export", help="also write the shipped model (fp16) here at the end (.pt)")
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    q.set_defaults(func=_train)

    q = fs.add_parser("track", help="track landmarks through a video")
    q.add_argument("video", help="the video to track")
    add_output(q, "landmarks: .csv (a .json beside it too) or .json (a .csv beside it too)", required=True)
    q.add_argument("--model", default=str(DEFAULT_MODEL), help="landmark model (default: the shipped models/face/franck.pt)")
    q.add_argument("--overlay", help="also write an overlay video here (.mp4, .mov or .mkv)")
    q.add_argument("--smooth", type=float, default=1.0, help="one-euro filter strength (0: off)")
    q.add_argument("--min-score", type=float, default=0.5, help="face score below this marks a frame lost")
    _range_args(q)
    add_threads(q)
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    q.set_defaults(func=_track)

    q = fs.add_parser("evaluate", help="NME, failure rate, jitter, speed, robustness on the test split")
    q.add_argument("video", help="the video the labels are of")
    q.add_argument("--labels", default=str(DEFAULT_LABELS),
                   help=LABELS_HELP + " (default: the shipped models/face/franck_labels.npz)")
    q.add_argument("--model", default=str(DEFAULT_MODEL), help="landmark model (default: the shipped models/face/franck.pt)")
    q.add_argument("--second-labels", help="a second labeller's labels: reported as the labeller floor")
    q.add_argument("--compare-model", help="a second model (e.g. trained without augmentation)")
    q.add_argument("--split", default="test", choices=["train", "val", "test"], help="which frames")
    q.add_argument("--no-conditions", action="store_true", help="skip the darker/blurred/... robustness runs")
    q.add_argument("--smooth", type=float, default=1.0, help="one-euro filter strength (0: off)")
    add_threads(q)
    add_fp32(q, "no bfloat16-inference comparison run (default: run it where the CPU has AMX); tracking "
                "runs in float32")
    hidden(q, "--no-bf16", dest="fp32", action="store_true")  # the old spelling of --fp32
    add_report(q)
    hidden(q, "--json", dest="report")  # the old spelling of --report
    q.set_defaults(func=_evaluate)
