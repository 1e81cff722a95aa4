"""``perfcap speech ...``: thin CLI over :mod:`perfcap.speech`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from perfcap.errors import PerfcapError

DEFAULT_DATA = str(Path.home() / ".cache" / "perfcap" / "speech-data")


def _text_arg(t: str) -> str:
    p = Path(t)
    if len(t) < 255 and p.suffix.lower() in (".txt", ".lab") and p.is_file():
        return p.read_text(encoding="utf-8", errors="replace")
    if len(t) < 255 and p.suffix.lower() in (".txt", ".lab"):
        raise PerfcapError(f"transcript file not found: {p}")
    return t


def cmd_generate(a) -> int:
    from perfcap.speech import data

    stats = data.generate(a.out, n_train=a.n_train, n_val_per_voice=a.n_val_per_voice, seed=a.seed)
    if a.real:
        from perfcap.speech import realdata

        stats["real"] = realdata.generate_real(a.out, a.n_piper_train, a.n_piper_val, a.n_piper_test, a.seed)
    print(json.dumps({"out": a.out, **stats}))
    return 0


def cmd_train(a) -> int:
    from perfcap.speech.train import TrainConfig, train

    cfg = TrainConfig(data=a.data, out=a.out, steps=a.steps, batch=a.batch, lr=a.lr, seed=a.seed,
                      threads=a.threads, bf16=a.bf16, aug=not a.no_aug, eval_every=a.eval_every,
                      ckpt_every=a.ckpt_every, norm=a.norm, loss=a.loss, real_share=a.real_share,
                      p_mic=a.p_mic, p_band=a.p_band, snr_db=(a.snr_min, a.snr_max))
    best = train(cfg, resume=a.resume)
    print(f"best model: {best}")
    if a.export:
        import shutil

        shutil.copyfile(best, a.export)
        print(f"exported to {a.export}")
    return 0


def _curves_for(a):
    """Curves for ``animate``/``preview``: the model, or rules on aligned phonemes (``--transcript``)."""
    from perfcap.speech import align, audio, data, infer
    from perfcap.speech.features import FPS

    x = audio.load(a.audio)
    phones = None
    if getattr(a, "transcript", None):
        phones = align.align(x, _text_arg(a.transcript), a.lang, a.align)
        c100 = data.target_curves(phones, len(x))
        curves = infer.postprocess(c100, FPS, a.fps, a.sharpen, a.sharpen_width, a.smooth)
        curves.metadata = {"source": f"rules+{a.align}", "phones": [p.to_dict() for p in phones]}
    else:
        model = infer.get_model(a.model)
        curves = infer.animate(x, model, a.fps, a.sharpen, a.sharpen_width, a.smooth, a.gate_db)
        curves.metadata = {"source": "unet", "model": str(a.model or infer.DEFAULT_MODEL.name)}
    return x, curves, phones


def cmd_animate(a) -> int:
    from perfcap.speech import export, rules

    x, curves, phones = _curves_for(a)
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

    x = audio.load(a.audio)
    phones = align.align(x, _text_arg(a.transcript), a.lang, a.align)
    write_text_atomic(a.output, json.dumps([p.to_dict() for p in phones], ensure_ascii=False, indent=0),
                      inputs=[a.audio])
    print(f"wrote {a.output} ({len(phones)} phones)")
    return 0


def cmd_evaluate(a) -> int:
    from perfcap.anim.io import write_text_atomic
    from perfcap.speech import evaluate

    rep = evaluate.run(a.data, a.model, split=a.split, max_per_voice=a.max_per_voice,
                       max_align_per_voice=a.max_align_per_voice, real=not a.no_real, bf16=a.bf16)
    if a.output:
        write_text_atomic(a.output, json.dumps(rep, indent=1, ensure_ascii=False) + "\n")
    print(evaluate.summary(rep))
    if a.check:
        ok = evaluate.passes(rep)
        print(f"targets met on {a.split}" if ok else f"targets NOT met on {a.split}")
        return 0 if ok else 1
    return 0


def cmd_preview(a) -> int:
    from perfcap.speech import preview

    x, curves, _ = _curves_for(a)
    preview.render(a.audio, x, curves, a.output, size=a.size)
    print(f"wrote {a.output}")
    return 0


def cmd_finetune(a) -> int:
    """Fine-tune the speech model on recorded lines with transcripts (see :mod:`perfcap.speech.finetune`)."""
    from perfcap.speech import finetune

    s = finetune.finetune(a.lines, a.out, base_model=a.model, steps=a.steps, lr=a.lr, language=a.lang,
                          resume=a.resume, threads=a.threads, batch=a.batch, seed=a.seed)
    print(f"fine-tuned on {len(s['accepted'])} lines ({s['hours']['accepted']:.3f} h), "
          f"{len(s['refused'])} refused; wrote {s['model']} and {Path(a.out) / 'lines.json'}")
    return 0


def _post_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fps", type=float, default=30.0, help="output frame rate (default 30)")
    p.add_argument("--sharpen", type=float, default=0.0, help="sharpening strength (0 = off)")
    p.add_argument("--sharpen-width", type=float, default=2.0, help="sharpening width in frames")
    p.add_argument("--smooth", type=float, default=0.0, help="Gaussian smoothing, sigma in frames")


def _source_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("audio", help="WAV, FLAC, OGG, AIFF (any rate, mono or stereo)")
    p.add_argument("--model", default=None, help="speech model (default models/speech/speech_unet.pt)")
    p.add_argument("--transcript", default=None,
                   help="text or a .txt file: forced alignment + rules instead of the model")
    p.add_argument("--lang", default="en", help="transcript language, an espeak-ng voice (en, es, pt-br...)")
    p.add_argument("--align", default="auto", choices=["auto", "pocketsphinx", "dtw"])
    p.add_argument("--gate-db", type=float, default=-60.0, help="noise gate: frames under this dBFS rest")
    _post_args(p)


def register(subparsers) -> None:
    sp = subparsers.add_parser("speech", help="audio to facial animation curves")
    sub = sp.add_subparsers(dest="speech_cmd", metavar="command")
    sub.required = True

    p = sub.add_parser("generate-data", help="synthesize training data (TTS audio + rule curves), cached")
    p.add_argument("--out", default=DEFAULT_DATA)
    p.add_argument("--n-train", type=int, default=3000)
    p.add_argument("--n-val-per-voice", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--real", action=argparse.BooleanOptionalAction, default=True,
                   help="also the real voices: FSDD (aligned), the Piper neural voice, the real test clips (default: %(default)s)")
    p.add_argument("--n-piper-train", type=int, default=600, help="Piper utterances for training (default: %(default)s)")
    p.add_argument("--n-piper-val", type=int, default=40, help="(default: %(default)s)")
    p.add_argument("--n-piper-test", type=int, default=40, help="(default: %(default)s)")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("train", help="train the U-Net on generated data")
    p.add_argument("--data", default=DEFAULT_DATA)
    p.add_argument("--out", default="runs/speech")
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--eval-every", type=int, default=1000)
    p.add_argument("--ckpt-every", type=int, default=250)
    p.add_argument("--bf16", action="store_true", help="bf16 autocast for the forward pass")
    p.add_argument("--no-aug", action="store_true")
    p.add_argument("--norm", choices=("cmvn", "both", "global"), default="cmvn",
                   help="feature normalisation in the model: local cmvn, raw + cmvn side by side, or the training set's only (default: %(default)s)")
    p.add_argument("--loss", choices=("balanced", "l1"), default="balanced",
                   help="balanced: per-control scale, L1+L2, lip aperture; l1: the first model's (default: %(default)s)")
    p.add_argument("--real-share", type=float, default=0.3,
                   help="share of crops from real and neural-TTS utterances (default: %(default)s)")
    p.add_argument("--p-mic", type=float, default=0.5, help="probability of microphone colouring (default: %(default)s)")
    p.add_argument("--p-band", type=float, default=0.3, help="probability of a band limit or codec (default: %(default)s)")
    p.add_argument("--snr-min", type=float, default=0.0, help="background noise SNR range, dB (default: %(default)s)")
    p.add_argument("--snr-max", type=float, default=30.0, help="(default: %(default)s)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/ckpt.pt")
    p.add_argument("--export", default=None, help="copy the best model here at the end")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("animate", help="audio -> curves (JSON/CSV) and mouth cues")
    _source_args(p)
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--format", default=None, choices=["json", "csv", "tsv", "rhubarb-json", "rhubarb-tsv"],
                   help="json/csv: curves; tsv: curve table; rhubarb-*: mouth cues (default from suffix)")
    p.add_argument("--names", default="arkit", choices=["arkit", "ict"])
    p.add_argument("--cues", default=None, help="also write Rhubarb mouth cues (.json or .tsv)")
    p.set_defaults(func=cmd_animate)

    p = sub.add_parser("say", help="text -> TTS audio + rule curves from exact phoneme timings")
    p.add_argument("text", help="text or a .txt file")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--wav", default=None, help="write the synthesized audio here")
    p.add_argument("--engine", default="espeak", choices=["espeak", "mbrola", "flite", "festival"])
    p.add_argument("--voice", default="en-us", help="espeak-ng voice (en-us+f3, es, pt-br), MBROLA (us1), flite (slt), "
                   "festival (kal_diphone)")
    p.add_argument("--rate", type=int, default=175, help="espeak-ng words per minute")
    p.add_argument("--format", default=None, choices=["json", "csv", "tsv", "rhubarb-json", "rhubarb-tsv"])
    p.add_argument("--names", default="arkit", choices=["arkit", "ict"])
    _post_args(p)
    p.set_defaults(func=cmd_say)

    p = sub.add_parser("align", help="forced alignment: audio + transcript -> timed phonemes (JSON)")
    p.add_argument("audio")
    p.add_argument("--transcript", required=True)
    p.add_argument("--lang", default="en")
    p.add_argument("--align", default="auto", choices=["auto", "pocketsphinx", "dtw"])
    p.add_argument("-o", "--output", required=True)
    p.set_defaults(func=cmd_align)

    p = sub.add_parser("evaluate", help="the animate path vs the rules on held-out voices: r, closures, cues")
    p.add_argument("--data", default=DEFAULT_DATA)
    p.add_argument("--split", default="test", choices=["val", "test"],
                   help="val chooses settings; test is only reported (default test)")
    p.add_argument("--model", default=None, help="speech model (default models/speech/speech_unet.pt)")
    p.add_argument("--max-per-voice", type=int, default=40, help="utterances per voice (default 40)")
    p.add_argument("--max-align-per-voice", type=int, default=30,
                   help="English synthetic utterances per voice for the rules path via alignment (0: skip)")
    p.add_argument("--no-real", action="store_true", help="skip the recordings in ../shared/data/speech")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast for the model path")
    p.add_argument("--check", action="store_true", help="exit 1 unless the issue's targets hold on the split")
    p.add_argument("-o", "--output", default=None, help="write the full report (JSON)")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("preview", help="render the ICT face driven by the curves, with audio, to MP4")
    _source_args(p)
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--size", type=int, default=360, help="face panel height in pixels")
    p.set_defaults(func=cmd_preview)

    p = sub.add_parser("finetune", help="fine-tune the model on your recorded lines (audio + same-named .txt)")
    p.add_argument("--lines", required=True, help="folder of audio files (.wav .flac .ogg .aiff .mp3) with "
                   "same-named .txt transcripts (searched recursively)")
    p.add_argument("--out", required=True, help="run folder: model.pt, lines.json, checkpoints")
    p.add_argument("--model", default=None, help="base model (default models/speech/speech_unet.pt)")
    p.add_argument("--steps", type=int, default=600, help="training steps (default: %(default)s)")
    p.add_argument("--lr", type=float, default=3e-4, help="peak learning rate (default: %(default)s)")
    p.add_argument("--batch", type=int, default=16, help="4 s crops per step (default: %(default)s)")
    p.add_argument("--lang", default="en", help="transcript language, an espeak-ng voice (en, es, pt-br...)")
    p.add_argument("--seed", type=int, default=0, help="validation split and training draws (default: %(default)s)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--resume", action="store_true", help="continue from OUT/ckpt.pt")
    p.set_defaults(func=cmd_finetune)
