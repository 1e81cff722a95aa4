"""Every shipped model and data file under models/ has its card beside it (STEM.card.md: solver.pt -> solver.card.md), and the card is the
card of that very file: its sha256 and size, and the fields a reproduction needs."""

from __future__ import annotations

import hashlib
import re

import pytest

from perfcap.config import REPO_ROOT

MODELS = sorted(p for p in (REPO_ROOT / "models").rglob("*") if p.is_file() and p.suffix != ".md")
FIELDS = ("File", "Data", "Split", "Command", "Steps", "Wall time", "Metrics")


def test_there_are_shipped_models():
    names = {p.name for p in MODELS}
    assert {"solver.pt", "franck.pt", "speech_unet.pt"} <= names


@pytest.mark.parametrize("model", MODELS, ids=lambda p: str(p.relative_to(REPO_ROOT)))
def test_card_beside_the_model_matches_it(model):
    card = model.with_suffix(".card.md")
    assert card.is_file(), f"{model.name} has no card {card.name} beside it"
    text = card.read_text()
    rows = dict(re.findall(r"^\| (File|Data|Split|Command|Steps|Wall time|Metrics) \| (.+) \|$", text, re.M))
    assert set(rows) == set(FIELDS)
    digest = hashlib.sha256(model.read_bytes()).hexdigest()
    assert f"sha256 `{digest}`" in rows["File"], "the card describes another version of the file"
    assert f"{model.stat().st_size:,} bytes" in rows["File"]
