"""Data generation and training on a tiny real set: shards, held-out voices, checkpoint and resume."""

import json

import numpy as np
import torch

from perfcap.speech import data
from perfcap.speech.train import TrainConfig, crop, train


def test_generate_train_resume(tmp_path):
    st = data.generate(tmp_path / "d", n_train=6, n_val_per_voice=1, shard_size=3, progress=False, n_vocal=5)
    assert st == {"train": 6, "val": len(data.voices("val")), "test": len(data.voices("test")), "vocal": 5}
    tr, va = data.load_split(tmp_path / "d", "train"), data.load_split(tmp_path / "d", "val")
    vocal = [u for u in tr if u["meta"]["engine"] == "vocal"]
    assert len(vocal) == 5 and not any(u["meta"]["engine"] == "vocal" for u in va)
    tr = [u for u in tr if u["meta"]["engine"] != "vocal"]
    held = {u["meta"]["voice"] for u in va}
    assert not held & {u["meta"]["voice"] for u in tr}
    assert {u["meta"]["language"] for u in va} == {"en", "es", "pt"}
    for u in tr:
        assert abs(len(u["curves"]) - (len(u["audio"]) // 160 + 1)) <= 1
    cfg = TrainConfig(data=str(tmp_path / "d"), out=str(tmp_path / "run"), steps=3, batch=2, crop_s=1.0,
                      eval_every=3, ckpt_every=2, widths=(16, 24, 32, 40))
    best = train(cfg, progress=False)
    assert best.exists()
    cfg.steps = 5
    train(cfg, resume=True, progress=False)
    ck = torch.load(tmp_path / "run" / "ckpt.pt", weights_only=True)
    assert ck["step"] == 5
    hist = json.loads((tmp_path / "run" / "history.json").read_text())
    assert [h["step"] for h in hist] == [3, 5]


def test_speed_crop_retimes_curves():
    rng = np.random.default_rng(0)
    n = 300
    curves = np.zeros((n, 23), np.float16)
    curves[100:110, 0] = 1.0  # an event at 1.00-1.10 s
    a = np.zeros((n - 1) * 160, np.int16)
    a[100 * 160:110 * 160] = 10000
    utt = {"audio": a, "curves": curves}
    for speed in (0.8, 1.25):
        for _ in range(5):
            au, cu, _ = crop(utt, 200, speed, rng)
            env = np.abs(au).reshape(-1, 160).max(1) > 0.1
            on_a = np.flatnonzero(env)
            on_c = np.flatnonzero(cu[:, 0] > 0.5)
            if len(on_a) and len(on_c):
                assert abs(on_a.mean() - on_c.mean()) <= 1.5


def test_vocalization_opens_the_jaw_with_its_loudness():
    """A held open vowel (MBROLA, no words): the target jaw follows the loudness, rest where it is quiet."""
    import random

    from perfcap.speech.controls import INDEX

    rng = random.Random(3)
    for _ in range(6):
        u = data.vocalization(rng)
        assert len(u.curves) == len(u.audio) // 160 + 1
        frames = np.abs(u.audio[: (len(u.audio) // 160) * 160]).reshape(-1, 160).max(1)
        jaw = u.curves[: len(frames), INDEX["jawOpen"]]
        near = np.maximum.reduce([frames, np.r_[frames[1:], 0], np.r_[0, frames[:-1]]])  # frame k's +-10 ms
        quiet = near < 0.02 * frames.max()
        assert jaw[quiet].max(initial=0) < 0.05  # the mouth rests in the silence around it
        if u.meta["params"]["vowel"] in ("A", "{", "V"):  # open vowels open the jaw where they are loud
            assert jaw[frames > 0.5 * frames.max()].mean() > 0.3
