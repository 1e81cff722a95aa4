import numpy as np

from perfcap.face.labels import save_labels
from perfcap.face.train import TrainConfig, export_model, load_model, train
from perfcap.face.model import ModelConfig
from perfcap.testing.crafted import Payload


def test_train_checkpoint_resume_export(tmp_path, labels, franck):
    small = labels.subset(labels.frames < 24)
    lab_path = tmp_path / "l.csv"
    save_labels(small, lab_path)
    cfg = TrainConfig(steps=3, batch=8, eval_every=1000, ckpt_every=2, warmup=1,
                      model=ModelConfig(widths=(8, 16, 16, 16), stem=8, hidden=32))
    s = train(franck, small, tmp_path / "run", cfg, progress=False)
    assert s["steps"] == 3 and (tmp_path / "run" / "ckpt.pt").exists()
    cfg.steps = 5
    s2 = train(franck, small, tmp_path / "run", cfg, progress=False)
    assert s2["steps"] == 5 and s2["train_time_s"] >= s["train_time_s"]
    out = export_model(tmp_path / "run" / "ckpt.pt", tmp_path / "m.pt")
    m, pkg = load_model(out)
    assert pkg["step"] == 5 and m.cfg.widths == (8, 16, 16, 16)
    assert np.isfinite(m(__import__("torch").zeros(1, 1, 96, 96))[0].detach().numpy()).all()


def test_crafted_face_model_is_refused_without_running_code(tmp_path):
    import pytest
    import torch

    from perfcap.errors import PerfcapError
    from perfcap.face.train import load_model

    marker = tmp_path / "pwned"
    bad = tmp_path / "model.pt"
    torch.save({"format": "perfcap-face-model", "model": {}, "meta": Payload(marker)}, bad)
    with pytest.raises(PerfcapError, match="refused"):
        load_model(bad)
    assert not marker.exists()
