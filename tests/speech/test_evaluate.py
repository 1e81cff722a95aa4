"""``perfcap speech evaluate``: the closure metric, driven controls, cue accuracy, the report and the CLI."""

import json
import random

import numpy as np
import pytest

from perfcap.cli.main import main
from perfcap.speech import data
from perfcap.speech import evaluate as E
from perfcap.speech.controls import CONTROLS, INDEX, lip_aperture
from perfcap.speech.phonemes import espeak_synth
from perfcap.speech.rules import curves_from_phones

GROUP = {"voice": "en/espeak:en-us", "kind": "synthetic", "language": "en", "engine": "espeak"}


@pytest.fixture(scope="module")
def bilabial_line():
    """Rules curves ``[frames, N]`` at 100 Hz of an espeak-ng sentence full of p/b/m, and its phones."""
    _, sr, phones = espeak_synth("Bob and Pam must bump the big map, maybe by May, Mum.", "en-us")
    return curves_from_phones(phones, 100.0, phones[-1].end), phones


def test_closures_shut_on_rules_curves_and_open_when_closure_removed(bilabial_line):
    ref, phones = bilabial_line
    shut, total = E.closure_counts(ref, phones)
    assert total >= 12 and shut == total  # the rules shut the lips on every p/b/m
    broken = ref.copy()
    broken[:, INDEX["mouthClose"]] = 0.0
    broken[:, INDEX["jawOpen"]] = np.maximum(broken[:, INDEX["jawOpen"]], 0.3)  # jaw held open
    assert E.closure_counts(broken, phones) == (0, total)
    # a mouth that never opens shows no closure either (the vowel peak floor)
    assert E.closure_counts(np.zeros_like(ref), phones) == (0, total)
    # one missed closure is one fewer: the metric counts segments
    s0, s1 = E.class_segments(phones, E.BILABIAL)[3]
    k0, k1 = E.segment_frames(s0, s1, len(ref), pad=3)
    one = ref.copy()
    one[k0:k1, INDEX["mouthClose"]] = 0.0
    one[k0:k1, INDEX["jawOpen"]] = 0.4
    assert lip_aperture(one)[k0:k1].min() > 0.3
    assert E.closure_counts(one, phones) == (total - 1, total)


def test_segment_frames_short_segment_and_padding():
    assert E.segment_frames(0.101, 0.104, 100) == (10, 11)  # shorter than a frame: the nearest frame
    assert E.segment_frames(0.10, 0.15, 100) == (10, 15)
    assert E.segment_frames(0.10, 0.15, 100, pad=1) == (9, 16)
    assert E.segment_frames(0.0, 0.02, 1, pad=1) == (0, 1)  # clipped to the curves


def test_driven_controls_and_min_driven_r(bilabial_line):
    ref, phones = bilabial_line
    g = E.group_metrics([E.score(ref, ref, phones, GROUP, pred_phones=phones)])
    for c in ("jawOpen", "mouthClose", "mouthPress_L"):
        assert g["per_control"][c]["driven"] and g["per_control"][c]["r"] == pytest.approx(1.0)
    for c in ("jawForward", "cheekPuff_L", "mouthDimple_R"):  # the rules never move these
        assert not g["per_control"][c]["driven"] and g["per_control"][c]["r"] is None
    assert g["min_driven_r"] == pytest.approx(1.0) and g["jawOpen_r"] == pytest.approx(1.0)
    assert set(g["per_control"]) == set(CONTROLS)
    # collapse the closure controls, as the shipped model does: they become the worst driven controls
    pred = ref.copy()
    pred[:, INDEX["mouthClose"]] = 0.0
    g = E.group_metrics([E.score(pred, ref, phones, GROUP)])
    assert g["min_driven_control"] == "mouthClose" and g["min_driven_r"] == 0.0  # constant: r undefined -> 0
    assert g["per_control"]["mouthClose"]["r"] is None and g["jawOpen_r"] == pytest.approx(1.0)
    # without mouthClose only the jaw (min 0.12 on a closure) narrows the lips: some closures are missed
    assert g["closure_rate"] < 1.0 and g["reference_closure_rate"] == 1.0


def test_cue_accuracy_of_reference_against_itself(bilabial_line):
    ref, phones = bilabial_line
    g = E.group_metrics([E.score(ref, ref, phones, GROUP, pred_phones=phones)])
    assert g["cue_accuracy"] == 1.0 and g["closure_rate"] == 1.0
    assert g["bilabial_as_A"] == g["reference_bilabial_as_A"] > 0.4
    # a mouth that never closes shows no bilabial frame as A
    broken = ref.copy()
    broken[:, INDEX["mouthClose"]] = 0.0
    broken[:, INDEX["jawOpen"]] = np.maximum(broken[:, INDEX["jawOpen"]], 0.3)
    g = E.group_metrics([E.score(broken, ref, phones, GROUP)])
    assert g["bilabial_as_A"] == 0.0 and g["cue_accuracy"] < 0.9


def test_reference_shapes_mark_long_laterals_h():
    _, _, phones = espeak_synth("Lull lilly all will fall.", "en-us", rate=90)
    ref = curves_from_phones(phones, 100.0, phones[-1].end)
    sh = E.reference_shapes(ref, phones)
    assert len(sh) == len(ref) and (sh == "H").any()


def test_scream_is_loud_rising_and_open():
    a, env = E.scream()
    assert len(a) == len(env) == 3 * 16000 and np.abs(a).max() > 0.8
    assert abs(np.argmax(env) / 16000 - 1.5) < 0.01
    # the pitch rises: glottal period (autocorrelation peak) early vs late
    def period(x):
        ac = np.correlate(x, x, "full")[len(x) - 1:]
        return np.argmax(ac[16:200]) + 16
    early, late = a[int(0.9 * 16000):int(1.1 * 16000)], a[int(2.0 * 16000):int(2.2 * 16000)]
    assert period(late) < period(early)


def _tiny_cache(root, split="val"):
    """A two-utterance data cache (espeak-ng, one voice) in ``root/split``."""
    rng = random.Random(0)
    utts = [data.synth_utterance("en", "espeak", "en-us+m3", t, rng)
            for t in ("Bob bought a map of the moon.", "Pam may probably bring me a big lamp.")]
    (root / split).mkdir(parents=True)
    data.write_shard(root / split / "shard_0000.npz", utts)
    return root


def test_cli_report_keys_and_check(tmp_path, capsys):
    cache = _tiny_cache(tmp_path / "cache")
    out = tmp_path / "r.json"
    args = ["speech", "evaluate", "--data", str(cache), "--split", "val", "--no-real",
            "--max-align-per-voice", "1", "--report", str(out)]
    assert main(args) == 0
    rep = json.loads(out.read_text())
    assert rep["split"] == "val" and rep["closure_fraction"] == E.CLOSURE_FRACTION
    for table in ("voices", "kinds", "languages", "kind_languages"):
        assert rep["heldout"][table]
    g = rep["heldout"]["kinds"]["synthetic"]
    assert g["utterances"] == 2 and g["closure_total"] >= 8 and g["reference_closure_rate"] == 1.0
    assert rep["rules_aligned"]["tried"] == 1 and "scream" in rep["nonspeech"]
    # no real voices in this split: the closure target on real voices cannot hold
    t = {x["group"] + ":" + x["metric"]: x for x in rep["targets"]}
    assert t["kinds/real:closure_rate"]["value"] is None and not rep["passes"]
    assert "kinds/real_read:cue_accuracy" not in t  # optional: only when real read speech is present
    text = capsys.readouterr().out
    assert "kind synthetic" in text and "FAIL" in text
    assert main(args + ["--check"]) == 1
    assert main(["speech", "evaluate", "--data", str(cache), "--split", "test", "--no-real"]) == 2  # no test split
