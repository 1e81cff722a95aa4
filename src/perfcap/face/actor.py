"""A new actor in one command: label a video with the teacher, fine-tune the shipped tracker on it,
export it, and say how much better it does than the shipped one.

:func:`fit_actor` runs ``run_labeller`` (mediapipe face mesh, the teacher; or takes labels the user
already has), splits the video by time as :func:`perfcap.face.train.time_split` (80 / 10 / 10 %), starts
from the weights of the shipped ``models/face/franck.pt`` (``train(..., init=...)``), keeps the checkpoint
with the lowest validation NME, exports it in fp16 (:func:`perfcap.face.train.export_model`), and tracks
the validation and test frames with it and with the base model (:func:`perfcap.face.evaluate.evaluate`:
cold start on the first frame of the split, filtered, lost frames counted as failures). It writes the
model, a model card beside it (``NAME.card.md``) and, when the teacher labelled the video, its labels
(``NAME_labels.npz``), so the card's command reproduces the model.

Why fine-tune rather than train afresh: the shipped tracker already knows faces, crops and the 68-point
layout and only has to move to a new face, lighting and camera; with the same 1200 steps a network
trained from scratch ended 10-20 % worse on validation and test on two clips. Measurements and the
choice of the defaults: ``docs/face-actor.md``.

Imports of torch and the training code are inside the functions: the CLI's parser reads the defaults
here without loading torch.
"""

from __future__ import annotations

import hashlib
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

from perfcap.config import REPO_ROOT
from perfcap.errors import PerfcapError, check_suffix, require_file

DEFAULT_BASE = REPO_ROOT / "models" / "face" / "franck.pt"
DEFAULT_STEPS = 1200  # of 300 / 600 / 1200: best on the validation split of two other people's clips
DEFAULT_LR = 1e-3  # peak; half the from-scratch rate: the start is already a face tracker
WARMUP = 50  # steps of linear warm-up: fresh AdamW moments on trained weights
BATCH = 64


def card_path(out: str | os.PathLike) -> Path:
    """``NAME.card.md`` beside the model ``NAME.pt``."""
    p = Path(out)
    return p.with_name(p.stem + ".card.md")


def labels_path(out: str | os.PathLike) -> Path:
    """``NAME_labels.npz`` beside the model ``NAME.pt`` (the teacher's labels, as ``franck_labels.npz``)."""
    p = Path(out)
    return p.with_name(p.stem + "_labels.npz")


def check_paths(video: str | os.PathLike, out: str | os.PathLike, base: str | os.PathLike,
                labels: str | os.PathLike | None = None) -> None:
    """Refuse, before any minute is spent, an output that is one of the inputs, is not ``.pt``, or whose
    card or labels file would land on an input; a missing video or base model."""
    from perfcap.anim.io import check_output

    require_file(video, "the actor's video")
    require_file(base, "the model to start from")
    ins = [video, base] + ([labels] if labels is not None else [])
    check_output(out, ins)  # first: '-o VIDEO' says "refusing to write over the input", not "unknown suffix"
    check_suffix(out, (".pt",))
    for extra in (card_path(out), labels_path(out)):
        check_output(extra, ins)


def command_line(video: str | os.PathLike, out: str | os.PathLike, steps: int, labels: str | None,
                 base: str | os.PathLike, threads: int, lr: float, batch: int, fp32: bool) -> str:
    """The ``perfcap face fit-actor`` command that makes this model (options at their default omitted)."""
    cmd = ["perfcap", "face", "fit-actor", str(video), "-o", str(out), "--steps", str(steps)]
    if labels is not None:
        cmd += ["--labels", str(labels)]
    if Path(base).resolve() != DEFAULT_BASE.resolve():
        cmd += ["--base", str(base)]
    if lr != DEFAULT_LR:
        cmd += ["--lr", f"{lr:g}"]
    if batch != BATCH:
        cmd += ["--batch", str(batch)]
    cmd += ["--fp32"] * fp32 + ["--threads", str(threads)]
    return shlex.join(cmd)


def split_counts(lab, n_frames: int) -> dict[str, int]:
    """Labelled frames with a face in each time split: ``{"train": n, "val": n, "test": n}``."""
    from perfcap.face.train import time_split

    v = lab.valid()
    return {k: int(((v.frames >= a) & (v.frames < b)).sum()) for k, (a, b) in time_split(n_frames).items()}


def _scores(video: str | os.PathLike, labels: Path, model: str | os.PathLike, threads: int) -> dict:
    """Tracking NME etc. of ``model`` on the val and test splits: ``{"val": metrics, "test": metrics}``
    (the filtered points, as ``perfcap face track`` writes them)."""
    from perfcap.face.evaluate import evaluate

    out = {}
    for split in ("val", "test"):
        rep = evaluate(video, labels, model, split=split, conditions=False, threads=threads, bf16=False)
        out[split] = {**rep["filtered"], "raw_nme": rep["raw"]["nme"], "range": rep["frames"]}
    return out


def track_speed(video: str | os.PathLike, lab, frames: tuple[int, int], model: str | os.PathLike,
                threads: int) -> float:
    """Frames per second of crop + network (the per-frame cost of tracking) on the labelled frames in
    ``frames`` (half-open range), crops from the labels. evaluate()'s own figure on a split of a few dozen
    frames is mostly the one-off face search of the cold start (~0.2 s), so it is not used here."""
    from perfcap.face.crop import crop_from_points
    from perfcap.face.track import Tracker
    from perfcap.face.video import read_frames

    v = lab.valid()
    sel = (v.frames >= frames[0]) & (v.frames < frames[1])
    idx, imgs = read_frames(video, v.frames[sel])
    crops = [crop_from_points(p) for p in v.points[sel]]
    tr = Tracker(model, threads=threads)
    for im, c in list(zip(imgs, crops))[:5]:  # warm-up: the first calls of a frozen graph are slow
        tr.infer(im, c)
    t0 = time.perf_counter()
    for im, c in zip(imgs, crops):
        tr.infer(im, c)
    return len(idx) / max(time.perf_counter() - t0, 1e-9)


def fit_actor(
    video: str | os.PathLike, out: str | os.PathLike, steps: int = DEFAULT_STEPS,
    labels: str | os.PathLike | None = None, base: str | os.PathLike = DEFAULT_BASE,
    work_dir: str | os.PathLike | None = None, threads: int = 1, progress: bool = True,
    lr: float = DEFAULT_LR, batch: int = BATCH, fp32: bool = False,
) -> dict:
    """Label ``video`` (unless ``labels`` names a label file), fine-tune ``base`` on it for ``steps``
    steps, write the fp16 model to ``out`` (``.pt``, atomically) with its card, and return the report.

    ``work_dir`` keeps the checkpoints (a rerun with the same folder resumes from its ``ckpt.pt``);
    ``None``: a temporary folder, removed at the end. The report's NMEs are tracking NMEs (mean point
    error / outer inter-ocular distance, NaN-free: lost frames are left out of ``nme`` and counted in
    ``failure_rate``/``lost_rate``); times in seconds.
    """
    from perfcap.config import cpu_has_fast_bf16
    from perfcap.face.labels import check_against_video, load_labels, save_labels
    from perfcap.face.train import TrainConfig, export_model, load_model, time_split, train
    from perfcap.face.video import video_info

    if steps < 1:
        raise PerfcapError(f"--steps must be at least 1 (got {steps})")
    check_paths(video, out, base, labels)
    out = Path(out)
    t_start = time.time()
    say = (lambda m: print(m, file=sys.stderr, flush=True)) if progress else (lambda m: None)
    base_net, _ = load_model(base)
    k = base_net.cfg.n_points
    del base_net
    info = video_info(video)

    t0 = time.time()
    if labels is not None:
        lab = load_labels(labels)
        label_src = str(labels)
    else:
        from perfcap.face.labeller import run_labeller

        say(f"labelling {video} with the teacher (mediapipe face mesh) ...")
        lab = run_labeller(video)
        label_src = str(labels_path(out))
    t_label = time.time() - t0
    if lab.n_points != k:
        where = labels if labels is not None else "the labeller's output"
        raise PerfcapError(f"{where}: {lab.n_points} points per frame, the base model {base} has {k}; "
                           "give labels of the same landmark set")
    n_frames = info.n_frames or int(lab.frames.max()) + 1
    check_against_video(lab, n_frames, info.width, info.height, where=str(labels or "the labels"))
    counts = split_counts(lab, n_frames)
    empty = [s for s, n in counts.items() if n == 0]
    if empty:
        sp = time_split(n_frames)
        where = ", ".join(f"{sp[s][0]}-{sp[s][1] - 1}" for s in empty)
        raise PerfcapError(f"{video}: no labelled face in the {' and '.join(empty)} split"
                           f"{'s' if len(empty) > 1 else ''} (frames {where}); a fine-tune needs faces in "
                           "all three: give a longer video or labels that cover it")

    tmp = tempfile.TemporaryDirectory(prefix="perfcap-fit-actor-") if work_dir is None else None
    wd = Path(tmp.name if tmp else work_dir)
    try:
        wd.mkdir(parents=True, exist_ok=True)
        lab_eval = save_labels(lab, wd / "labels.npz")  # evaluate() reads labels from a file
        bf16 = not fp32 and cpu_has_fast_bf16()
        cfg = TrainConfig(steps=steps, batch=batch, lr=lr, warmup=min(WARMUP, max(1, steps // 5)), bf16=bf16,
                          threads=threads, eval_every=max(25, steps // 6), ckpt_every=max(25, steps // 6))
        say(f"fine-tuning {Path(base).name} for {steps} steps on {counts['train']} frames "
            f"(validation {counts['val']}, test {counts['test']}) ...")
        t0 = time.time()
        s = train(video, lab, wd / "run", cfg, progress=progress, init=base)
        t_train = time.time() - t0
        best = wd / "run" / "best.pt"
        export_model(best if best.exists() else wd / "run" / "ckpt.pt", out)
        if labels is None:
            save_labels(lab, labels_path(out), inputs=[video])
        say("tracking the validation and test frames with the fine-tuned and the base model ...")
        t0 = time.time()
        tuned = _scores(video, lab_eval, out, threads)
        base_sc = _scores(video, lab_eval, base, threads)
        fps = track_speed(video, lab, time_split(n_frames)["test"], out, threads)
        t_eval = time.time() - t0
    finally:
        if tmp is not None:
            tmp.cleanup()
    rep = {
        "video": str(video), "model": str(out), "card": str(card_path(out)), "labels": label_src,
        "base": str(base), "labeller": lab.meta.get("labeller", ""), "frames": n_frames,
        "labelled": int(len(lab.frames)), "found": int(lab.found.sum()), "split": time_split(n_frames),
        "split_labelled": counts, "steps": int(s["steps"]), "lr": lr, "batch": batch, "bf16": bf16,
        "threads": threads, "best_val_nme_crops": s["best_val_nme"], "history": s["history"],
        "time_s": {"label": round(t_label, 1), "train": round(t_train, 1), "evaluate": round(t_eval, 1),
                   "total": round(time.time() - t_start, 1)},
        "fps_video": info.fps, "fps_track": fps,
        "tuned": tuned, "base_scores": base_sc,
        "command": command_line(video, out, steps, None if labels is None else str(labels), base, threads, lr,
                                batch, fp32),
        "width": info.width, "height": info.height,
    }
    write_card(rep)
    return rep


def _f(x: float) -> str:
    return "n/a" if x != x else f"{x:.4f}"  # NaN: every frame lost


def format_report(rep: dict) -> str:
    """The base-vs-tuned table: val and test tracking NME, test failure and lost rates."""
    rows = [("base " + Path(rep["base"]).name, rep["base_scores"]), ("tuned " + Path(rep["model"]).name, rep["tuned"])]
    w = max(len(r[0]) for r in rows) + 2
    sp = rep["split"]
    lines = [f"{'model':{w}s}{'val NME':>10s}{'test NME':>10s}{'test fail@0.08':>16s}{'test lost':>11s}"]
    for name, sc in rows:
        lines.append(f"{name:{w}s}{_f(sc['val']['nme']):>10s}{_f(sc['test']['nme']):>10s}"
                     f"{sc['test']['failure_rate']:>16.3f}{sc['test']['lost_rate']:>11.3f}")
    t = rep["time_s"]
    tv, bv = rep["tuned"]["val"]["nme"], rep["base_scores"]["val"]["nme"]
    if tv != tv or tv > bv:  # NaN (every frame lost) or worse; a base that lost every frame compares False
        lines.append("note: the base model does better on the validation split; more frames or steps may help, "
                     "or keep the base model")
    lines.append(f"val frames {sp['val'][0]}-{sp['val'][1] - 1} ({rep['tuned']['val']['frames']} labelled), test "
                 f"{sp['test'][0]}-{sp['test'][1] - 1} ({rep['tuned']['test']['frames']}); tracked from a cold start, "
                 f"filtered; time: label {t['label']:.0f} s, train {t['train']:.0f} s, evaluate {t['evaluate']:.0f} s")
    return "\n".join(lines)


def summary_line(rep: dict) -> str:
    b, t = rep["base_scores"]["test"]["nme"], rep["tuned"]["test"]["nme"]
    return (f"fitted {Path(rep['model']).name} to {Path(rep['video']).name}: {rep['labelled']} frames labelled "
            f"({rep['found']} with a face), {rep['steps']} steps, {rep['time_s']['total'] / 60:.1f} min; test NME "
            f"{_f(b)} (base) -> {_f(t)}; crop + net {rep['fps_track']:.0f} frames/s -> {rep['model']}, {rep['card']}")


def _sha256(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def write_card(rep: dict) -> Path:
    """``NAME.card.md`` in the style of ``models/face/franck.card.md``: data, split, command, steps, time,
    metrics (base vs fine-tuned, same frames)."""
    from perfcap.anim.io import write_text_atomic

    m, sp, t = Path(rep["model"]), rep["split"], rep["time_s"]
    tu, ba = rep["tuned"], rep["base_scores"]
    rng = lambda s: f"{sp[s][0]}–{sp[s][1] - 1}"  # noqa: E731
    hist = ", ".join(f"{h['step']}: {h['val_nme']:.4f}" for h in rep["history"]) or "none"
    teacher = rep["labels"] == str(labels_path(m))
    text = f"""# Model card: `{m.name}` — per-actor facial landmark tracker (fine-tuned)

| | |
|---|---|
| File | `{m.name}`, {m.stat().st_size:,} bytes, sha256 `{_sha256(m)}` |
| Data | `{rep['video']}` ({rep['frames']} frames, {rep['fps_video']:g} fps, {rep['width']} × {rep['height']}) with the labels `{rep['labels']}` ({rep['labelled']} frames, {rep['found']} with a face) |
| Split | by time: train frames {rng('train')}, validation {rng('val')}, test {rng('test')} |
| Command | `{rep['command']}` |
| Start | `{Path(rep['base']).name}` (its weights and architecture) |
| Steps | {rep['steps']} at batch {rep['batch']}, full augmentation, AdamW peak lr {rep['lr']:g} cosine, {'bf16 autocast' if rep['bf16'] else 'float32'} |
| Wall time | {t['total']:.0f} s in all: labelling {t['label']:.0f} s, fine-tuning {t['train']:.0f} s, evaluation {t['evaluate']:.0f} s ({rep['threads']} thread{'s' if rep['threads'] != 1 else ''}) |
| Metrics | test NME **{_f(tu['test']['nme'])}** (base model {_f(ba['test']['nme'])}), failure rate {tu['test']['failure_rate']:.3f} (base {ba['test']['failure_rate']:.3f}); crop + net {rep['fps_track']:.0f} frames/s |

**What**: `{Path(rep['base']).name}` fine-tuned on one actor's video by `perfcap face fit-actor`. Expect it
to track *this* actor in conditions like this video's.

## Data

- Video: `{rep['video']}`.
- Labels: `{rep['labels']}` — {'the teacher (' + rep['labeller'] + '), every frame, mapped to 68 iBUG points' if teacher else 'given with --labels' + (' (' + rep['labeller'] + ')' if rep['labeller'] else '')}.
- Split by time: train frames {rng('train')} (80 %), validation {rng('val')} (10 %, model selection: the
  checkpoint of lowest validation NME is exported), test {rng('test')} (10 %, never seen in training or
  selection). Labelled faces per split: {rep['split_labelled']['train']} / {rep['split_labelled']['val']} / {rep['split_labelled']['test']}.

## Training

Validation NME (crops from the labels, every 4th validation frame) by step: {hist}.

## Evaluation

Tracking from a cold start on the first frame of each split (own face search), default filter
(`--smooth 1`), on the same frames for both models; NME = mean point error / outer inter-ocular
distance over tracked frames, failure = NME > 0.08 or lost.

| model | val NME | test NME | test failure rate | test lost |
|---|---|---|---|---|
| base `{Path(rep['base']).name}` | {_f(ba['val']['nme'])} | {_f(ba['test']['nme'])} | {ba['test']['failure_rate']:.3f} | {ba['test']['lost_rate']:.3f} |
| fine-tuned `{m.name}` | {_f(tu['val']['nme'])} | {_f(tu['test']['nme'])} | {tu['test']['failure_rate']:.3f} | {tu['test']['lost_rate']:.3f} |

## Limits

- One actor, one video; the labels are the teacher's, so the model inherits its conventions and is
  judged against them (on franck a second labeller differs from them by NME 0.013).
- Validation and test are the last 20 % of the same video: they measure this session, not a new one.
"""
    return write_text_atomic(card_path(m), text, inputs=[rep["video"]])
