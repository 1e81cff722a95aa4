"""``perfcap face ...``: label, train, track, evaluate. Thin wrappers over :mod:`perfcap.face`."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from perfcap.cli.common import (BF16_UNITS, JSON, add_fp32, add_max_frames, add_output, add_report, add_threads,
                                check_suffix, commands, hidden, positive, require_file, require_path, use_bf16)
from perfcap.config import REPO_ROOT
from perfcap.errors import PerfcapError

DEFAULT_MODEL = REPO_ROOT / "models" / "face" / "franck.pt"
DEFAULT_RIG = REPO_ROOT / "models" / "face" / "rig.pt"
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


def _fit_actor(a: argparse.Namespace) -> int:
    from perfcap.face.actor import fit_actor, format_report, summary_line

    positive("--steps", a.steps)
    positive("--threads", a.threads)
    if a.report:
        check_suffix(a.report, JSON)
    if a.labels:
        require_path(a.labels)
    rep = fit_actor(a.video, a.output, steps=a.steps, labels=a.labels, base=a.base, work_dir=a.work_dir,
                    threads=a.threads, progress=not a.quiet, lr=a.lr, batch=a.batch, fp32=a.fp32)
    print(summary_line(rep))
    print(format_report(rep))
    if a.report:
        from perfcap.anim.io import write_text_atomic

        write_text_atomic(a.report, json.dumps(rep, indent=1, default=str) + "\n", inputs=[a.video])
        print(f"wrote {a.report}")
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


def _render(a: argparse.Namespace) -> int:
    from perfcap.face.synth import generate, save_renders

    positive("--n", a.n)
    if not 0.0 <= a.teeth <= 1.0:
        raise PerfcapError(f"--teeth must lie in 0..1, not {a.teeth}")
    data = generate(a.n, seed=a.seed, size=a.size, real_backgrounds=not a.no_real_backgrounds, progress=not a.quiet,
                    teeth=a.teeth)
    paths = save_renders(data, a.output, pngs=a.png)
    print(f"rendered {a.n} faces ({a.size} px) -> {a.output} ({', '.join(p.name for p in paths)})")
    return 0


def _rig(a: argparse.Namespace) -> int:
    from perfcap.anim.curves import write
    from perfcap.face.rig import rig_video, write_preview

    from perfcap.speech.export import SUFFIX_FORMATS, write_head

    require_file(a.video)
    require_file(a.model)
    check_suffix(a.output, tuple(SUFFIX_FORMATS))
    if a.preview:
        check_suffix(a.preview, OVERLAY_SUFFIXES)
    lab = None
    if a.landmarks:
        from perfcap.face.labels import load_labels

        if a.method != "fit":
            raise PerfcapError("--landmarks feeds the fitting path: give --method fit too")
        require_path(a.landmarks)
        lab = load_labels(a.landmarks)
    res = rig_video(a.video, a.model, method=a.method, smooth=a.smooth, start=a.start, stop=_stop(a),
                    threads=a.threads, landmarks=lab, progress=not a.quiet, min_score=a.min_score,
                    eyes=not a.no_eyes, mirror=not a.no_mirror, mouth=not a.no_mouth)
    fmt = SUFFIX_FORMATS[next(x for x in SUFFIX_FORMATS if a.output.lower().endswith(x))]
    if fmt in ("gltf", "usd", "fbx"):  # the ICT head, its 53 shapes animated (the pose stays in the curves)
        write_head(res.to_curves("ict"), a.output, fmt, inputs=[a.video, a.model])
    else:
        write(res.to_curves(a.names), a.output, inputs=[a.video, a.model])
    n, nf = len(res.frames), int(res.found.sum())
    print(f"rigged {n} frames ({nf} found, {n - nf} lost; method {a.method}) at {res.fps_processing:.0f} "
          f"frames/s -> {a.output}")
    if a.preview:
        write_preview(a.video, res, a.preview)
        print(f"preview -> {a.preview}")
    if nf == 0:
        raise PerfcapError(f"no face found in any frame of {a.video}")
    return 0


def _train_rig(a: argparse.Namespace) -> int:
    from perfcap.face.model import RigConfig
    from perfcap.face.rig_train import RigTrainConfig, export_rig, train_rig

    if a.export:
        check_suffix(a.export, (".pt",))
    real = None
    if a.real_video:
        from perfcap.face.labels import load_labels
        from perfcap.face.rig_train import real_frames

        require_file(a.real_video)
        require_path(a.real_labels)
        real = real_frames(a.real_video, load_labels(a.real_labels))
    cfg = RigTrainConfig(steps=a.steps, batch=a.batch, lr=a.lr, bf16=use_bf16(a.fp32), seed=a.seed,
                         threads=a.threads, eval_every=a.eval_every, model=RigConfig(size=a.size),
                         real_frac=a.real_frac if real is not None else 0.0)
    if a.init:
        require_file(a.init)
    s = train_rig(a.renders, a.val, a.output, cfg, resume=not a.restart, progress=not a.quiet, real=real, init=a.init)
    best = Path(a.output) / "best.pt"
    src = best if best.exists() else Path(a.output) / "ckpt.pt"
    if a.export:
        export_rig(src, a.export, val_dir=a.val, parts_from=a.init)
        print(f"exported {src} -> {a.export}")
    print(f"trained {s['steps']} steps in {s['train_time_s']:.0f}s; checkpoints in {a.output}")
    return 0


def _train_part(a: argparse.Namespace) -> int:
    from perfcap.face.parts import PARTS, PartTrainConfig, attach_part, check_share, part_config, train_part

    part = PARTS[a.part]
    if a.export:
        check_suffix(a.export, (".pt",))
        require_file(a.rig)
        check_share(a.share)
    cfg = PartTrainConfig(steps=a.steps, batch=a.batch, lr=a.lr, bf16=use_bf16(a.fp32), seed=a.seed,
                          threads=a.threads, eval_every=a.eval_every, model=part_config(part, a.size))
    if a.init:
        require_file(a.init)
    s = train_part(part, a.renders, a.val, a.output, cfg, resume=not a.restart, progress=not a.quiet, init=a.init)
    best = Path(a.output) / "best.pt"
    src = best if best.exists() else Path(a.output) / "ckpt.pt"
    if a.export:
        attach_part(part, a.rig, src, a.export, a.val, share=a.share)
        print(f"exported {a.rig} with the {part.key} network of {src} -> {a.export}")
    print(f"trained {s['steps']} steps in {s['train_time_s']:.0f}s; checkpoints in {a.output}")
    return 0


def _evaluate_rig(a: argparse.Namespace) -> int:
    from perfcap.face.evaluate_rig import CLIPS, evaluate_rig, format_report

    require_file(a.model)
    if a.renders:
        require_path(a.renders)
    if a.tracker:
        require_file(a.tracker)
    if a.report:
        check_suffix(a.report, JSON)
    clips = CLIPS if a.clips is None else [c for c in a.clips if c != "none"]
    unknown = sorted(set(clips) - set(CLIPS))
    if unknown:
        raise PerfcapError(f"unknown clip(s) {', '.join(unknown)} (have {', '.join(CLIPS)}, or none)")
    rep = evaluate_rig(a.model, a.renders, methods=a.methods, clips=clips, tracker_model=a.tracker,
                       photos=not a.no_photos, render_limit=a.limit)
    print(format_report(rep))
    if a.report:
        from perfcap.anim.io import write_text_atomic

        write_text_atomic(a.report, json.dumps(rep, indent=1) + "\n", inputs=[a.model])
        print(f"wrote {a.report}")
    return 0


def _training_args(q: argparse.ArgumentParser, folder: str, steps: int, batch: int, size: int = 96) -> None:
    """The options both face trainings take: checkpoint folder, schedule, size, precision, export."""
    add_output(q, "checkpoint folder (resumes from ckpt.pt there)", default=folder, metavar="FOLDER")
    q.add_argument("--steps", type=int, default=steps, help="training steps")
    q.add_argument("--batch", type=int, default=batch, help="crops per step")
    q.add_argument("--lr", type=float, default=2e-3, help="peak learning rate")
    q.add_argument("--size", type=int, default=size, help="crop side in pixels")
    add_fp32(q, f"train in float32 (default: bfloat16 autocast {BF16_UNITS}, else float32)")
    q.add_argument("--seed", type=int, default=0, help="initialisation and training draws")
    add_threads(q)
    q.add_argument("--eval-every", type=int, default=500, help="validate (and keep the best) every N steps")
    q.add_argument("--restart", action="store_true", help="ignore an existing checkpoint")
    q.add_argument("--export", help="also write the shipped model (fp16) here at the end (.pt)")
    q.add_argument("--quiet", action="store_true", help="no progress bar")


def _range_args(q: argparse.ArgumentParser) -> None:
    q.add_argument("--start", type=int, default=0, help="first frame")
    add_max_frames(q, "at most this many frames from --start (default: to the end)")
    hidden(q, "--stop", type=int, default=None)  # the old spelling: the end frame (exclusive)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("face", help="facial capture: landmark tracking, rig controls, synthetic faces")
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
    _training_args(q, "runs/face", steps=6000, batch=64)
    q.add_argument("--no-augment", action="store_true", help="train without augmentation (for comparison)")
    q.set_defaults(func=_train)

    from perfcap.face import actor  # standard library only at import: the defaults, no torch

    q = fs.add_parser("fit-actor", help="a new actor in one command: label a video, fine-tune the shipped "
                      "tracker on it, export it, report base vs fine-tuned NME")
    q.add_argument("video", help="the actor's video")
    add_output(q, "the fine-tuned model (.pt); its card NAME.card.md (and, when labelled here, NAME_labels.npz) "
               "go beside it", required=True)
    q.add_argument("--labels", help=LABELS_HELP + " (default: label the video with the teacher, mediapipe face "
                   "mesh, which needs .venv-labeller)")
    q.add_argument("--steps", type=int, default=actor.DEFAULT_STEPS, help="fine-tuning steps")
    q.add_argument("--base", default=str(DEFAULT_MODEL), help="model to start from (default: the shipped "
                   "models/face/franck.pt)")
    q.add_argument("--lr", type=float, default=actor.DEFAULT_LR, help="peak learning rate")
    q.add_argument("--batch", type=int, default=actor.BATCH, help="crops per step")
    q.add_argument("--work-dir", help="keep the checkpoints here (a rerun resumes from its ckpt.pt; "
                   "default: a temporary folder, removed)")
    add_fp32(q, f"train in float32 (default: bfloat16 autocast {BF16_UNITS}, else float32)")
    add_threads(q)
    add_report(q)
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    q.set_defaults(func=_fit_actor)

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

    q = fs.add_parser("rig", help="rig controls (53 blend shape weights, ARKit names) and head pose per frame")
    q.add_argument("video", help="the video to read")
    add_output(q, "curves: .json, .csv or .tsv (the speech stage's formats: weights, head pose, found); or the "
                  "ICT head with its 53 shapes animated: .glb, .gltf, .usda, .usdc, .fbx", required=True)
    q.add_argument("--method", default="cnn", choices=["cnn", "fit"],
                   help="cnn: the image-to-rig network; fit: landmarks fitted by least squares")
    q.add_argument("--model", default=str(DEFAULT_RIG), help="rig model (default: the shipped models/face/rig.pt)")
    q.add_argument("--landmarks", help="with --method fit: tracked landmarks to fit (" + LABELS_HELP + "; "
                   "default: the rig network's own)")
    q.add_argument("--preview", help="also a video of the input beside the ICT head it drives (.mp4, .mov, .mkv)")
    q.add_argument("--smooth", type=float, default=1.0, help="one-euro filter strength (0: off)")
    q.add_argument("--min-score", type=float, default=0.9, help="face score below this marks a frame lost")
    q.add_argument("--names", default="arkit", choices=["arkit", "ict"], help="control names in the output")
    q.add_argument("--no-eyes", action="store_true",
                   help="read the eyes with the face network, not the eye network (faster, cruder eyes)")
    q.add_argument("--no-mouth", action="store_true",
                   help="read the mouth with the face network, not the mouth network (faster, cruder lips)")
    q.add_argument("--no-mirror", action="store_true",
                   help="read each crop once, not also mirrored (faster; v2's head rotation error on the validation "
                        "renders 3.37 deg mean, 3.02 with the mirror)")
    _range_args(q)
    add_threads(q)
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    q.set_defaults(func=_rig)

    q = fs.add_parser("train-rig", help="train the image-to-rig CNN on renders (perfcap face render)")
    q.add_argument("renders", nargs="+", help="training folders written by perfcap face render")
    q.add_argument("--val", required=True, help="validation folder (picks the checkpoint)")
    q.add_argument("--real-video", help="a real actor's video: part of each batch, supervised on its landmarks")
    q.add_argument("--real-labels", default=str(DEFAULT_LABELS),
                   help="that video's landmarks (default: the shipped franck labels)")
    q.add_argument("--real-frac", type=float, default=0.2, help="share of each batch from --real-video")
    q.add_argument("--init", help="fine-tune: start from this rig model's face network (e.g. models/face/rig.pt); "
                                  "its eye and mouth networks join --export unchanged")
    _training_args(q, "runs/face_rig", steps=5000, batch=96)
    q.set_defaults(func=_train_rig)

    for key, what, steps, size in (("eyes", "the eye network (a crop of each eye)", 8000, 48),
                                   ("mouth", "the mouth network (a crop of the lips and jaw)", 6000, 64)):
        q = fs.add_parser(f"train-{key}", help=f"train {what} of the rig on renders (perfcap face render --size 288)")
        q.add_argument("renders", nargs="+", help="training folders written by perfcap face render --size 288")
        q.add_argument("--val", required=True, help="validation folder (picks the checkpoint and the floors)")
        q.add_argument("--rig", default=str(DEFAULT_RIG), help=f"with --export: the rig model the {key} network joins")
        q.add_argument("--init", help=f"fine-tune: start from this rig model's {key} network (e.g. models/face/rig.pt)")
        q.add_argument("--share", type=float, default=1.0,
                       help=f"with --export: the {key} network's weight in its controls, the face network's reading "
                            "the rest (default 1: it replaces the face network's reading)")
        _training_args(q, f"runs/face_{key}", steps=steps, batch=128, size=size)
        q.set_defaults(func=_train_part, part=key)

    q = fs.add_parser("evaluate-rig", help="rig accuracy: held-out renders, real video and photos vs MediaPipe")
    q.add_argument("--model", default=str(DEFAULT_RIG), help="rig model (default: the shipped models/face/rig.pt)")
    q.add_argument("--renders", help="held-out renders (a perfcap face render folder): MAE and rotation error")
    q.add_argument("--limit", type=int, default=None, help="at most this many renders")
    q.add_argument("--methods", nargs="+", default=["cnn", "fit"], choices=["cnn", "fit"], help="paths to compare")
    q.add_argument("--clips", nargs="+", default=None,
                   help="which of ../shared/data/face/more/videos (default: all five; 'none': franck only)")
    q.add_argument("--tracker", help="also fit franck's landmarks from this per-actor tracker (e.g. models/face/franck.pt)")
    q.add_argument("--no-photos", action="store_true", help="skip the neutral/smiling photo pairs")
    add_report(q)
    q.set_defaults(func=_evaluate_rig)

    q = fs.add_parser("render", help="synthetic faces (ICT head) with their exact rig weights, pose, landmarks")
    q.add_argument("--n", type=int, required=True, help="how many faces")
    add_output(q, "folder: renders.npz, contact_sheet.png (and images/, labels.csv with --png)", metavar="FOLDER",
               required=True)
    q.add_argument("--seed", type=int, default=0, help="the draws (training, validation and test sets differ)")
    q.add_argument("--size", type=int, default=144, help="rendered window side in pixels")
    q.add_argument("--png", action="store_true", help="also one PNG per face and a labels.csv")
    q.add_argument("--teeth", type=float, default=0.0,
                   help="share of smiles that part the lips over the teeth (upper lip raised, jaw barely open); "
                        "0 gives each seed the faces it gave before (the rig cards' validation and test renders)")
    q.add_argument("--no-real-backgrounds", action="store_true",
                   help="plain, noise and ramp backgrounds only (no frames of ../shared's franck.mp4)")
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    q.set_defaults(func=_render)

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
    add_fp32(q, f"no bfloat16-inference comparison run (default: run it {BF16_UNITS}); tracking "
                "runs in float32")
    hidden(q, "--no-bf16", dest="fp32", action="store_true")  # the old spelling of --fp32
    add_report(q)
    hidden(q, "--json", dest="report")  # the old spelling of --report
    q.set_defaults(func=_evaluate)
