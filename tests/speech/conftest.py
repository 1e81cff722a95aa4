import numpy as np
import pytest

from perfcap.config import shared_dir


@pytest.fixture(scope="session")
def shared():
    d = shared_dir()
    if not (d / "data" / "speech").is_dir():
        pytest.fail(f"shared data not found at {d} (set PERFCAP_SHARED to the folder holding data/)")
    return d


@pytest.fixture(scope="session")
def en_line():
    """A real English sentence synthesized by espeak-ng with its phoneme events, at 16 kHz."""
    from perfcap.speech import audio, phonemes

    a, sr, ph = phonemes.espeak_synth("Bob might bump a purple map, but he will not stop.", "en-us")
    return audio.resample(a, sr), ph


@pytest.fixture(scope="session")
def wav_line(tmp_path_factory, en_line):
    import soundfile as sf

    p = tmp_path_factory.mktemp("speech") / "line.wav"
    a, _ = en_line
    # stereo 44.1 kHz, to exercise resampling and downmix
    from perfcap.speech.audio import resample

    b = resample(a, 16000, 44100)
    sf.write(str(p), np.stack([b, b * 0.8], 1), 44100)
    return p
