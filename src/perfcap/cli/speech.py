"""``perfcap speech ...``: thin CLI over :mod:`perfcap.speech`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from perfcap.cli.common import (BF16_UNITS, JSON, add_fp32, add_output, add_report, add_threads, check_suffix,
                                commands, hidden, require_file, require_folder, use_bf16)
from perfcap.errors import no_such

DEFAULT_DATA = str(Path.home() / ".cache" / "perfcap" / "speech-data")
NO_DATA = "a data cache: make one with `perfcap speech generate-data`"
CUE_SUFFIXES = (".json", ".tsv", ".txt")


def _text_arg(t: str) -> str:
    p = Path(t)
    if len(t) < 255 and p.suffix.lower() in (".txt", ".lab") and p.is_file():
        return p.read_text(encoding="utf-8", errors="replace")
    if len(t) < 255 and p.suffix.lower() in (".txt", ".lab"):
        raise no_such(p, hint="a transcript")
    return t


def cmd_generate(a) -> int:
    from perfcap.speech import data

    stats = data.generate(a.output, n_train=a.n_train, n_val_per_voice=a.n_val_per_voice, seed=a.seed,
                          n_vocal=a.n_vocal)
    if a.real:
        from perfcap.speech import realdata

        stats["real"] = realdata.generate_real(a.output, a.n_piper_train, a.n_piper_val, a.n_piper_test, a.seed,
                                               asterisk=a.asterisk, deep=a.deep,
                                               n_piper_bilabial=a.n_piper_bilabial)
    print(json.dumps({"out": a.output, **stats}))
    return 0


def cmd_train(a) -> int:
    from perfcap.speech.train import TrainConfig, train

    require_folder(a.data, NO_DATA)
    if a.export:
        check_suffix(a.export, (".pt",))
    if a.init:
        require_file(a.init)
    cfg = TrainConfig(data=a.data, out=a.output, steps=a.steps, batch=a.batch, lr=a.lr, seed=a.seed,
                      threads=a.threads, bf16=use_bf16(a.fp32), aug=not a.no_augment, eval_every=a.eval_every,
                      ckpt_every=a.ckpt_every, norm=a.norm, loss=a.loss, real_share=a.real_share,
                      p_mic=a.p_mic, p_band=a.p_band, snr_db=(a.snr_min, a.snr_max), init=a.init or "",
                      cue_head=a.cue_head, cue_weight=a.cue_weight)
    best = train(cfg, resume=a.resume)
    print(f"best model: {best}")
    if a.export:
        import shutil

        shutil.copyfile(best, a.export)
        print(f"exported to {a.export}")
    return 0


def _source_inputs(a) -> None:
    require_file(a.audio)
    if a.model:
        require_file(a.model)


def _curves_for(a):
    """Curves for ``animate``/``preview``: the model, or rules on aligned phonemes (``--transcript``)."""
    from perfcap.speech import align, audio, data, infer
    from perfcap.speech.features import FPS

    phones = None
    if getattr(a, "transcript", None):
        x = audio.load(a.audio)  # alignment needs the whole line
        phones = align.align(x, _text_arg(a.transcript), a.lang, a.align)
        c100 = data.target_curves(phones, len(x))
        curves = infer.postprocess(c100, FPS, a.fps, a.sharpen, a.sharpen_width, a.smooth)
        curves.metadata = {"source": f"rules+{a.align}", "phones": [p.to_dict() for p in phones]}
    else:  # streamed from the file: hours of audio in bounded memory, with a progress bar
        model = infer.get_model(a.model)
        curves = infer.animate_file(a.audio, model, a.fps, a.sharpen, a.sharpen_width, a.smooth, a.gate_db,
                                    progress=True)
        curves.metadata = {**curves.metadata, "source": "unet", "model": str(a.model or infer.DEFAULT_MODEL.name)}
    return curves, phones


def cmd_animate(a) -> int:
    from perfcap.config import keep_freed_memory
    from perfcap.speech import export, rules

    _source_inputs(a)
    keep_freed_memory()  # the U-Net's blocks reuse the freed memory of the last: 0.87x wall on an hour
    if a.format is None:
        check_suffix(a.output, export.SUFFIX_FORMATS, "or give --format")
    if a.cues:
        check_suffix(a.cues, CUE_SUFFIXES)
    curves, phones = _curves_for(a)
    cues = rules.mouth_cues_from_phones(phones, curves.values, curves.fps) if phones else None
    export.write(curves, a.output, a.format, a.names, sound_file=str(a.audio), cues=cues, inputs=[a.audio])
    if a.cues:
        fmt = "rhubarb-tsv" if Path(a.cues).suffix.lower() in (".tsv", ".txt") else "rhubarb-json"
        export.write(curves, a.cues, fmt, sound_file=str(a.audio), cues=cues, inputs=[a.audio])
    print(f"wrote {a.output} ({len(curves.values)} frames at {curves.fps:g} fps, {curves.duration:.2f} s)")
    return 0


def cmd_say(a) -> int:
    """Text -> TTS audio + rule curves from the engine's exact phoneme timings."""
    import soundfile as sf

    from perfcap.anim.io import atomic_path
    from perfcap.speech import audio, export, infer, phonemes, rules
    from perfcap.speech.features import FPS

    if a.format is None:
        check_suffix(a.output, export.SUFFIX_FORMATS, "or give --format")
    if a.wav:
        check_suffix(a.wav, (".wav",))
    text = _text_arg(a.text)
    if a.engine == "espeak":
        x, sr, phones = phonemes.espeak_synth(text, a.voice, a.rate)
    elif a.engine == "mbrola":
        x, sr, phones = phonemes.mbrola_synth(text, a.voice)
    elif a.engine == "festival":
        x, sr, phones = phonemes.festival_synth(text, a.voice if a.voice != "en-us" else "kal_diphone")
    else:
        x, sr, phones = phonemes.flite_synth(text, a.voice)
    c100 = rules.curves_from_phones(phones, FPS, len(x) / sr)
    curves = infer.postprocess(c100, FPS, a.fps, a.sharpen, a.sharpen_width, a.smooth)
    curves.metadata = {"source": f"rules+{a.engine}", "voice": a.voice, "text": text,
                       "phones": [p.to_dict() for p in phones]}
    cues = rules.mouth_cues_from_phones(phones, curves.values, curves.fps)
    if a.wav:
        with atomic_path(a.wav) as tmp:
            sf.write(str(tmp), audio.resample(x, sr), 16000, format="WAV")
    export.write(curves, a.output, a.format, a.names, sound_file=str(a.wav or ""), cues=cues)
    print(f"wrote {a.output}" + (f" and {a.wav}" if a.wav else ""))
    return 0


def cmd_align(a) -> int:
    from perfcap.anim.io import write_text_atomic
    from perfcap.speech import align, audio

    require_file(a.audio)
    check_suffix(a.output, JSON)
    x = audio.load(a.audio)
    phones = align.align(x, _text_arg(a.transcript), a.lang, a.align)
    write_text_atomic(a.output, json.dumps([p.to_dict() for p in phones], ensure_ascii=False, indent=0),
                      inputs=[a.audio])
    print(f"wrote {a.output} ({len(phones)} phones)")
    return 0


def cmd_evaluate(a) -> int:
    from perfcap.anim.io import write_text_atomic
    from perfcap.speech import evaluate

    require_folder(a.data, NO_DATA)
    if a.model:
        require_file(a.model)
    if a.report:
        check_suffix(a.report, JSON)
    rep = evaluate.run(a.data, a.model, split=a.split, max_per_voice=a.max_per_voice,
                       max_align_per_voice=a.max_align_per_voice, real=not a.no_real, compare_bf16=use_bf16(a.fp32))
    if a.report:
        write_text_atomic(a.report, json.dumps(rep, indent=1, ensure_ascii=False) + "\n")
    print(evaluate.summary(rep))
    if a.check:
        ok = evaluate.passes(rep)
        print(f"targets met on {a.split}" if ok else f"targets NOT met on {a.split}")
        return 0 if ok else 1
    return 0


def cmd_preview(a) -> int:
    from perfcap.speech import preview

    _source_inputs(a)
    check_suffix(a.output, (".mp4",))
    from perfcap.speech import audio

    curves, _ = _curves_for(a)
    preview.render(a.audio, audio.load(a.audio), curves, a.output, size=a.size)
    print(f"wrote {a.output}")
    return 0


def cmd_finetune(a) -> int:
    """Fine-tune the speech model on recorded lines with transcripts (see :mod:`perfcap.speech.finetune`)."""
    from perfcap.speech import finetune

    require_folder(a.lines, "a folder of recorded lines")
    if a.model:
        require_file(a.model)
    s = finetune.finetune(a.lines, a.output, base_model=a.model, steps=a.steps, lr=a.lr, language=a.lang,
                          resume=a.resume, threads=a.threads, batch=a.batch, seed=a.seed)
    print(f"fine-tuned on {len(s['accepted'])} lines ({s['hours']['accepted']:.3f} h), "
          f"{len(s['refused'])} refused; wrote {s['model']} and {Path(a.output) / 'lines.json'}")
    return 0


FORMATS = ["json", "csv", "tsv", "rhubarb-json", "rhubarb-tsv", "gltf", "usd", "fbx"]  # = speech.export.FORMATS (no import: --help stays light)
MODEL_HELP = "speech model (default: the shipped models/speech/speech_unet.pt)"


def _post_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fps", type=float, default=30.0, help="output frame rate")
    p.add_argument("--sharpen", type=float, default=0.0, help="sharpening strength (0: off)")
    p.add_argument("--sharpen-width", type=float, default=2.0, help="sharpening width in frames")
    p.add_argument("--smooth", type=float, default=0.0, help="Gaussian smoothing, sigma in frames (0: off)")


def _align_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--lang", default="en", help="transcript language, an espeak-ng voice (en, es, pt-br...)")
    p.add_argument("--align", default="auto", choices=["auto", "pocketsphinx", "dtw"],
                   help="forced aligner (auto: pocketsphinx for English, else DTW against espeak-ng)")


def _source_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("audio", help="WAV, FLAC, OGG, AIFF (any rate, mono or stereo)")
    p.add_argument("--model", default=None, help=MODEL_HELP)
    p.add_argument("--transcript", default=None,
                   help="text or a .txt file: forced alignment + rules instead of the model (default: the model)")
    _align_args(p)
    p.add_argument("--gate-db", type=float, default=-60.0, help="noise gate: frames under this dBFS rest")
    _post_args(p)


def _format_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--format", default=None, choices=FORMATS,
                   help="json/csv: curves; tsv: curve table; rhubarb-*: mouth cues (default: from the suffix of "
                        "--output, .json, .csv or .tsv)")
    p.add_argument("--names", default="arkit", choices=["arkit", "ict"], help="curve names: ARKit or ICT")


def register(subparsers) -> None:
    sp = subparsers.add_parser("speech", help="audio to facial animation curves")
    sub = commands(sp, "speech_cmd")

    p = sub.add_parser("generate-data", help="synthesize training data (TTS audio + rule curves), cached")
    add_output(p, "data cache folder (resumes what is there)", default=DEFAULT_DATA, metavar="FOLDER")
    p.add_argument("--n-train", type=int, default=3000, help="synthetic training utterances")
    p.add_argument("--n-val-per-voice", type=int, default=40, help="synthetic validation and test utterances per voice")
    p.add_argument("--seed", type=int, default=0, help="text, voice and prosody draws")
    p.add_argument("--n-vocal", type=int, default=0,
                   help="training vocalizations, held vowels from a grunt to a scream (the shipped model has none; "
                        "see its card)")
    p.add_argument("--real", action=argparse.BooleanOptionalAction, default=True,
                   help="also the real voices: FSDD and the Asterisk prompts (aligned), the Piper neural voice, "
                        "the real test clips")
    p.add_argument("--asterisk", action=argparse.BooleanOptionalAction, default=True,
                   help="with --real: the Asterisk prompts too (v3's cache had none; see the model card)")
    p.add_argument("--deep", action=argparse.BooleanOptionalAction, default=True,
                   help="with --asterisk: each prompt again as a deep voice (WORLD vocoder; v4's cache had none)")
    p.add_argument("--n-piper-train", type=int, default=600, help="Piper utterances for training")
    p.add_argument("--n-piper-val", type=int, default=40, help="Piper utterances for validation")
    p.add_argument("--n-piper-test", type=int, default=40, help="Piper utterances for test")
    p.add_argument("--n-piper-bilabial", type=int, default=1000,
                   help="more Piper training utterances, from sentences rich in p/b/m (v4's cache had none)")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("train", help="train the U-Net on generated data")
    p.add_argument("--data", default=DEFAULT_DATA, help="data cache from generate-data")
    add_output(p, "run folder: best.pt, last.pt, ckpt.pt, history.json", default="runs/speech", metavar="FOLDER")
    p.add_argument("--steps", type=int, default=5000, help="training steps")
    p.add_argument("--batch", type=int, default=16, help="crops per step")
    p.add_argument("--lr", type=float, default=2e-3, help="peak learning rate")
    p.add_argument("--seed", type=int, default=0, help="initialisation and training draws")
    add_threads(p)
    p.add_argument("--eval-every", type=int, default=1000, help="validate (and keep the best) every N steps")
    p.add_argument("--ckpt-every", type=int, default=250, help="write the resumable checkpoint every N steps")
    add_fp32(p, f"train in float32 (default: bfloat16 autocast {BF16_UNITS}, else float32; the shipped "
                "model was trained in float32)")
    p.add_argument("--no-augment", action="store_true", help="train without augmentation (for comparison)")
    p.add_argument("--norm", choices=("cmvn", "both", "global"), default="cmvn",
                   help="feature normalisation in the model: local cmvn, raw + cmvn side by side, or the training "
                        "set's only")
    p.add_argument("--loss", choices=("balanced", "l1"), default="balanced",
                   help="balanced: per-control scale, L1+L2, lip aperture; l1: the first model's")
    p.add_argument("--real-share", type=float, default=0.3,
                   help="share of crops from real and neural-TTS utterances")
    p.add_argument("--p-mic", type=float, default=0.5, help="probability of microphone colouring")
    p.add_argument("--p-band", type=float, default=0.3, help="probability of a band limit or codec")
    p.add_argument("--snr-min", type=float, default=0.0, help="background noise SNR range, lower end, dB")
    p.add_argument("--snr-max", type=float, default=30.0, help="background noise SNR range, upper end, dB")
    p.add_argument("--init", default=None, help="start from this model (.pt): its weights and feature "
                                                "normalisation (--norm then has no effect)")
    p.add_argument("--cue-head", action="store_true",
                   help="also learn Rhubarb's mouth shapes from the audio (animate's cues then come from it)")
    p.add_argument("--cue-weight", type=float, default=0.05, help="the cue head's loss weight")
    p.add_argument("--resume", action="store_true", help="continue from OUTPUT/ckpt.pt")
    p.add_argument("--export", default=None, help="copy the best model here at the end (.pt)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("animate", help="audio -> curves (JSON/CSV) and mouth cues")
    _source_args(p)
    add_output(p, "curves: .json, .csv or .tsv, or the ICT head animated: .glb, .gltf, .usda, .usdc, .fbx (or any name with --format)",
               required=True)
    _format_args(p)
    p.add_argument("--cues", default=None, help="also write Rhubarb mouth cues here (.json, or .tsv/.txt)")
    p.set_defaults(func=cmd_animate)

    p = sub.add_parser("say", help="text -> TTS audio + rule curves from exact phoneme timings")
    p.add_argument("text", help="text or a .txt file")
    add_output(p, "curves: .json, .csv or .tsv, or the ICT head animated: .glb, .gltf, .usda, .usdc, .fbx (or any name with --format)",
               required=True)
    p.add_argument("--wav", default=None, help="also write the synthesized audio here (.wav)")
    p.add_argument("--engine", default="espeak", choices=["espeak", "mbrola", "flite", "festival"],
                   help="speech synthesizer")
    p.add_argument("--voice", default="en-us", help="espeak-ng voice (en-us+f3, es, pt-br), MBROLA (us1), flite (slt), "
                   "festival (kal_diphone)")
    p.add_argument("--rate", type=int, default=175, help="espeak-ng words per minute")
    _format_args(p)
    _post_args(p)
    p.set_defaults(func=cmd_say)

    p = sub.add_parser("align", help="forced alignment: audio + transcript -> timed phonemes (JSON)")
    p.add_argument("audio", help="WAV, FLAC, OGG, AIFF (any rate, mono or stereo)")
    p.add_argument("--transcript", required=True, help="text or a .txt file")
    _align_args(p)
    add_output(p, "timed phonemes (.json)", required=True)
    p.set_defaults(func=cmd_align)

    p = sub.add_parser("evaluate", help="the animate path vs the rules on held-out voices: r, closures, cues")
    p.add_argument("--data", default=DEFAULT_DATA, help="data cache from generate-data")
    p.add_argument("--split", default="test", choices=["val", "test"],
                   help="val chooses settings; test is only reported")
    p.add_argument("--model", default=None, help=MODEL_HELP)
    p.add_argument("--max-per-voice", type=int, default=40, help="utterances per voice")
    p.add_argument("--max-align-per-voice", type=int, default=30,
                   help="English synthetic utterances per voice for the rules path via alignment (0: skip)")
    p.add_argument("--no-real", action="store_true", help="skip the recordings in ../shared/data/speech")
    add_fp32(p, f"no bfloat16-vs-float32 comparison (default: run it {BF16_UNITS}); the model path "
                "runs in float32, as animate does")
    p.add_argument("--check", action="store_true", help="exit 1 unless the issue's targets hold on the split")
    add_report(p, "also write the full report here (.json)")
    hidden(p, "-o", "--output", dest="report")  # the old spelling of --report
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("preview", help="render the ICT face driven by the curves, with audio, to MP4")
    _source_args(p)
    add_output(p, "preview video (.mp4)", required=True)
    p.add_argument("--size", type=int, default=360, help="face panel height in pixels")
    p.set_defaults(func=cmd_preview)

    p = sub.add_parser("finetune", help="fine-tune the model on your recorded lines (audio + same-named .txt)")
    p.add_argument("--lines", required=True, help="folder of audio files (.wav .flac .ogg .aiff .mp3) with "
                   "same-named .txt transcripts (searched recursively)")
    add_output(p, "run folder: model.pt, lines.json, checkpoints", required=True, metavar="FOLDER")
    p.add_argument("--model", default=None, help="base model (default: the shipped models/speech/speech_unet.pt)")
    p.add_argument("--steps", type=int, default=600, help="training steps")
    p.add_argument("--lr", type=float, default=3e-4, help="peak learning rate")
    p.add_argument("--batch", type=int, default=16, help="4 s crops per step")
    p.add_argument("--lang", default="en", help="transcript language, an espeak-ng voice (en, es, pt-br...)")
    p.add_argument("--seed", type=int, default=0, help="validation split and training draws")
    add_threads(p)
    p.add_argument("--resume", action="store_true", help="continue from OUTPUT/ckpt.pt")
    p.set_defaults(func=cmd_finetune)
