"""The shipped model: size, loading, chunked = whole inference, and real behaviour on held-out voices."""

import numpy as np
import torch

from perfcap.speech import audio, infer, phonemes, rules
from perfcap.speech.controls import INDEX, N_CONTROLS, lip_aperture
from perfcap.speech.model import UNet1D, UNetConfig
from perfcap.speech.evaluate import pearson
from perfcap.testing.crafted import Payload


def test_shipped_model_small_and_loads():
    assert infer.DEFAULT_MODEL.is_file()
    assert infer.DEFAULT_MODEL.stat().st_size < 50 * 2 ** 20
    m = infer.get_model()
    assert isinstance(m, UNet1D) and not m.training


def test_chunked_prediction_equals_whole():
    # both normalisations: the local cmvn window must sit inside the chunk margin
    for norm in ("global", "cmvn", "both"):
        torch.manual_seed(0)
        m = UNet1D(UNetConfig(widths=(16, 24, 32, 40), norm=norm))
        m.eval()
        f = np.random.default_rng(0).standard_normal((3000, 39)).astype(np.float32)
        f[:, 0] += np.repeat(np.random.default_rng(1).uniform(-8, 0, 30), 100)  # loud and quiet stretches
        whole = infer.predict(f, m, chunk_frames=10 ** 6)
        chunked = infer.predict(f, m, chunk_frames=640, margin=256)
        assert np.abs(whole - chunked).max() < 1e-4, norm


def test_streamed_file_equals_whole_array(tmp_path, wav_line):
    """A file read block by block (bounded memory) gives the curves of the whole array, frame for frame,
    across chunk edges of the features (60 s) and the U-Net (6000 frames)."""
    import soundfile as sf

    x = audio.load(wav_line)
    long = np.concatenate([x, np.zeros(8000, np.float32)] * int(np.ceil(130 * 16000 / (len(x) + 8000))))
    p = tmp_path / "long.wav"
    sf.write(p, long, 16000, subtype="FLOAT")
    blocks = list(audio.stream(p))
    assert len(blocks) > 1 and np.array_equal(np.concatenate(blocks), long)
    m = infer.get_model()
    ref = infer.predict(infer.features_streamed(long), m)
    secs = []
    got, energy = infer.predict_stream(audio.stream(p), m, progress=secs.append)
    assert got.shape == ref.shape and np.abs(got - ref).max() < 1e-5
    assert abs(sum(secs) - len(long) / 16000) < 1e-9
    assert np.array_equal(infer._db_of(energy, len(ref)), infer.frame_db(long, len(ref)))
    a, b = infer.animate(audio.stream(p), m), infer.animate(long, m)
    assert np.abs(a.values - b.values).max() < 1e-5


def test_cmvn_removes_a_microphone_colouring():
    # a fixed filter on the audio is a constant added to the cepstra: the normalised features barely move
    from scipy.signal import lfilter

    from perfcap.speech.features import mfcc
    from perfcap.speech.model import local_cmvn
    from perfcap.speech.train import peaking_eq

    a, sr, _ = phonemes.espeak_synth("Bring the paper bag back to my mother.", "en-us", rate=160)
    a = audio.resample(a, sr)
    b = lfilter([1.0, -0.7], [1.0], peaking_eq(a.astype(np.float64), 1500.0, 9.0, 1.0)).astype(np.float32) * 0.3
    fa, fb = (torch.from_numpy(mfcc(x))[None] for x in (a, b))
    loud = fa[0, :, 0] > fa[0, :, 0].max() - 5
    raw = (fa - fb)[0, loud, 1:13].abs().mean()
    norm = (local_cmvn(fa, 201) - local_cmvn(fb, 201))[0, loud, :13].abs().mean()
    assert norm < 0.35 * raw, (float(norm), float(raw))


def test_window_sum_is_the_centred_sum_with_zeros_beyond_the_ends():
    from perfcap.speech.model import window_sum

    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 20.0, (2, 3, 6000))  # an hour-long block's scale: a float32 running sum would drift
    for window in (1, 5, 201):
        want = np.stack([[np.convolve(row, np.ones(window), "same") for row in ch] for ch in x])
        got = window_sum(torch.as_tensor(x, dtype=torch.float32), window).numpy()
        assert got.dtype == np.float32 and got.shape == x.shape
        np.testing.assert_allclose(got, want, atol=1e-3 * window ** 0.5)
    short = window_sum(torch.ones(1, 1, 3), 201)  # a window longer than the block: every frame sees all
    assert short.tolist() == [[[3.0, 3.0, 3.0]]]


def _heldout(text, voice):
    a, sr, ph = phonemes.espeak_synth(text, voice, rate=160)
    a = audio.resample(a, sr)
    ref = rules.curves_from_phones(ph, 100.0, (len(a) // 160 + 1) / 100.0)
    pred = infer.predict(infer.features_streamed(a), infer.get_model())[:, :N_CONTROLS]  # curves, not cue logits
    return pred, ref


def test_jaw_follows_rules_on_heldout_voices():
    # voices whose variant is never used in training (f4, m3)
    for text, voice, r_min in (("Every morning the old man walked his dog along the river bank.", "en-us+f4", 0.75),
                               ("El perro de mi vecino ladra todas las noches.", "es+f4", 0.6),
                               ("O menino comeu o bolo todo antes do jantar.", "pt-br+m3", 0.6)):
        pred, ref = _heldout(text, voice)
        r = pearson(pred[:, INDEX["jawOpen"]], ref[:, INDEX["jawOpen"]])
        assert r > r_min, (voice, r)
        assert np.abs(pred - ref).mean() < 0.12


def test_lips_shut_on_bilabials_of_heldout_voices():
    # issue 9: the first model shut 2-5 % of p/b/m; the retrained one must shut most of them, from audio alone
    from perfcap.speech.evaluate import closure_counts

    shut = total = 0
    for text, voice in (("Bob brought my mother a big map of Maple Bay.", "en-us+f4"),
                        ("Pablo compra pan y membrillo para mamá.", "es+f4"),
                        ("Pedro bebe um copo de limonada com a mãe.", "pt-br+m3")):
        a, sr, ph = phonemes.espeak_synth(text, voice, rate=160)
        a = audio.resample(a, sr)
        pred = infer.gate(infer.predict(infer.features_streamed(a), infer.get_model())[:, :N_CONTROLS], a)
        k, n = closure_counts(pred, ph)
        shut, total = shut + k, total + n
    assert total >= 15 and shut / total >= 0.75, (shut, total)


def test_silence_gives_closed_still_mouth():
    c = infer.animate(np.zeros(16000 * 2, np.float32), fps=30)
    assert c.values.shape[0] == 60
    assert lip_aperture(c.values).max() < 0.02 and np.abs(np.diff(c.values, axis=0)).max() < 1e-3


def test_crafted_model_file_is_refused_without_running_code(tmp_path):
    import pytest

    from perfcap.errors import PerfcapError

    marker = tmp_path / "pwned"
    bad = tmp_path / "model.pt"
    torch.save({"config": {}, "state_dict": {}, "extra": Payload(marker)}, bad)
    with pytest.raises(PerfcapError, match="not a perfcap speech model"):
        infer.load_model(bad)
    assert not marker.exists()
