"""The mouth-shape (cue) head: added without moving the curves, trained on the reference phones' shapes,
and what animate and the exports then write."""

import json

import numpy as np
import torch

from perfcap.cli.main import main
from perfcap.speech import data, infer
from perfcap.speech.controls import CUE_SHAPES, N_CONTROLS
from perfcap.speech.model import load, save, with_cue_head
from perfcap.speech.train import TrainConfig, crop, shape_targets, train


def test_adding_a_head_keeps_the_curves(tmp_path):
    shipped = infer.load_model()
    base = with_cue_head(shipped, 0).eval()  # the same curves, no head
    head = with_cue_head(base, len(CUE_SHAPES)).eval()
    x = torch.from_numpy(np.random.default_rng(0).standard_normal((1, 400, 39)).astype(np.float32))
    with torch.no_grad():
        a, b = base(x), head(x)
    assert b.shape == (1, 400, N_CONTROLS + len(CUE_SHAPES))
    torch.testing.assert_close(b[..., :N_CONTROLS], a)
    with torch.no_grad():
        torch.testing.assert_close(shipped.eval()(x)[..., :N_CONTROLS], a)
    save(head, tmp_path / "h.pt")
    again, _ = load(tmp_path / "h.pt")
    assert again.cfg.n_cues == len(CUE_SHAPES)


def test_animate_writes_the_heads_cues(tmp_path):
    """A head that always says D: D wherever the gate lets speech through, X in the silence around it."""
    model = with_cue_head(with_cue_head(infer.load_model(), 0), len(CUE_SHAPES)).eval()
    with torch.no_grad():
        bias = model.out.bias.view(-1, model.cfg.fold)  # channel c * fold + phase
        bias[N_CONTROLS:] = -20.0
        bias[N_CONTROLS + CUE_SHAPES.index("D")] = 20.0
    path = tmp_path / "d.pt"
    save(model, path, half=False)
    sr = 16000
    t = np.arange(sr) / sr
    audio = np.concatenate([np.zeros(sr), 0.3 * np.sin(2 * np.pi * 220 * t), np.zeros(sr)]).astype(np.float32)
    import soundfile as sf

    sf.write(tmp_path / "a.wav", audio, sr)
    out = tmp_path / "a.json"
    assert main(["speech", "animate", str(tmp_path / "a.wav"), "--model", str(path), "-o", str(out)]) == 0
    cues = json.loads(out.read_text())["metadata"]["mouthCues"]
    assert [c["value"] for c in cues] == ["X", "D", "X"]
    assert abs(cues[1]["start"] - 1.0) < 0.15 and abs(cues[1]["end"] - 2.0) < 0.15


def test_shape_targets_follow_the_crop(tmp_path):
    """The shapes of a crop are re-timed with its curves (speed change) and rest outside the utterance."""
    st = data.generate(tmp_path / "d", n_train=2, n_val_per_voice=1, shard_size=2, progress=False, n_vocal=0)
    assert st["train"] == 2
    u = data.load_split(tmp_path / "d", "train")[0]
    u["shapes"] = shape_targets(u)
    assert len(u["shapes"]) == len(u["curves"]) and set(np.unique(u["shapes"])) > {CUE_SHAPES.index("X")}
    n = 300  # an event at 1.00-1.10 s in the curves and the shapes: a crop must keep them together
    ev = {"audio": np.zeros((n - 1) * 160, np.int16), "curves": np.zeros((n, N_CONTROLS), np.float16),
          "shapes": np.full(n, CUE_SHAPES.index("B"), np.int8)}
    ev["curves"][100:110, 0] = 1.0
    ev["shapes"][100:110] = CUE_SHAPES.index("D")
    rng = np.random.default_rng(0)
    for speed in (0.8, 1.0, 1.25):
        for _ in range(5):
            _, c, sh = crop(ev, 200, speed, rng)
            assert np.array_equal(c[:, 0] > 0.5, sh == CUE_SHAPES.index("D")) or abs(
                np.flatnonzero(c[:, 0] > 0.5).mean() - np.flatnonzero(sh == CUE_SHAPES.index("D")).mean()) <= 1
            outside = c.sum(1) == 0  # before the start or after the end: silence, and the shape at rest
            assert set(sh[outside & (sh != CUE_SHAPES.index("B"))]) <= {CUE_SHAPES.index("X")}
    cfg = TrainConfig(data=str(tmp_path / "d"), out=str(tmp_path / "run"), steps=2, batch=2, crop_s=1.0,
                      eval_every=2, ckpt_every=2, widths=(16, 24, 32, 40), cue_head=True)
    best = train(cfg, progress=False)
    model, extra = load(best)
    assert model.cfg.n_cues == len(CUE_SHAPES) and "cues" in extra["val"]["en"]
