"""Filters along frames: linear interpolation between fitted frames, Savitzky-Golay on short takes."""

import numpy as np

from perfcap.anim.filters import interp_frames, savgol


def test_interp_frames_reproduces_a_linear_signal_between_samples():
    t = np.arange(41, dtype=float)
    x = np.stack([2.0 * t - 3.0, -t], axis=1)[:, :, None] * np.ones((1, 1, 3))  # [41, 2, 3]
    fit = np.arange(0, 41, 4)  # 0, 4, ..., 40
    y = interp_frames(x[fit], fit, t)
    assert y.shape == x.shape
    np.testing.assert_allclose(y, x, atol=1e-12)


def test_interp_frames_holds_the_ends_and_a_single_sample():
    x = np.array([[1.0], [3.0]])
    np.testing.assert_allclose(interp_frames(x, [2.0, 4.0], [0.0, 3.0, 9.0])[:, 0], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(interp_frames(x[:1], [5.0], [0.0, 7.0])[:, 0], [1.0, 1.0])


def test_savgol_keeps_a_parabola_and_shrinks_its_window_on_short_takes():
    t = np.linspace(-1, 1, 7)
    x = (3 * t ** 2 - t)[:, None]
    np.testing.assert_allclose(savgol(x, 9, 2), x, atol=1e-9)  # 7 frames < window 9: window shrinks to 7
    assert np.array_equal(savgol(x[:2], 9, 2), x[:2])  # too short for any window: unchanged


def test_savgol_is_scipys_interp_mode_on_noise():
    from scipy.signal import savgol_filter

    x = np.random.default_rng(0).normal(size=(200, 4, 3))
    for w in (5, 9, 31):
        np.testing.assert_allclose(savgol(x, w, 2), savgol_filter(x, w, 2, axis=0, mode="interp"), atol=1e-12)
    assert savgol(x.astype(np.float32), 9, 2).dtype == np.float32


def test_running_filters_are_scipys_nearest_mode():
    from scipy.ndimage import maximum_filter1d, median_filter, uniform_filter1d

    from perfcap.anim.filters import running

    x = np.random.default_rng(2).normal(size=(50, 4, 3))
    for size in (1, 4, 7):
        np.testing.assert_allclose(running(x, size, "median"), median_filter(x, size=(size, 1, 1), mode="nearest"))
        np.testing.assert_allclose(running(x[:, 0, 0], size, "mean"), uniform_filter1d(x[:, 0, 0], size, mode="nearest"))
    b = x[:, 0, 0] > 1.0
    assert np.array_equal(running(b, 9, "max"), maximum_filter1d(b, 9)) and running(b, 9, "max").dtype == bool
    ints = np.random.default_rng(3).integers(0, 4, 40)
    assert np.array_equal(running(ints, 7, "median"), median_filter(ints, size=7, mode="nearest"))
