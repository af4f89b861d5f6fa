"""σ from the plane-confidence curve (the same figures as the server's unit tests), bounds, and the
calibration figures on errors whose spread is known."""

from __future__ import annotations

import numpy as np

from bi3d_model.uncertainty import apply_bound, figures, fit_scale, sigma, sigma_metres


def test_sigma_of_a_step_and_of_a_spread_curve():
    conf = np.array([[1.0, 1.0], [1.0, 0.8], [0.0, 0.4], [0.0, 0.1]], np.float32).reshape(4, 1, 2)
    s = sigma(conf, [0, 3, 6, 9], 9)
    assert abs(s[0, 0] - 1.02) < 1e-5 and abs(s[0, 1] - 3.0) < 1e-5
    # the curve reaches (0, 1) and (max, 0) where the planes do not
    s = sigma(np.array([[[0.5]]], np.float32), [96], 192)
    assert abs(s[0, 0] - ((96 + 96 * 0.68) - 96 * 0.32) / 2) < 1e-3


def test_bounds():
    sig = np.array([0.5, 2.0, 1.0, 4.0, 0.2], np.float32)
    d = np.array([10.0, 20.0, np.nan, 40.0, 50.0], np.float32)
    over, bound, density = apply_bound("max_uncertainty_px", 1.5, sig, d)
    assert list(over) == [False, True, False, True, False] and density == 0.5 and bound == 1.5
    d = np.array([10, 20, 30, 40, 50], np.float32)
    over, bound, density = apply_bound("keep", 0.6, sig, d)
    assert bound == 1.0 and (~over).sum() == 3 and abs(density - 0.6) < 1e-9
    m = sigma_metres(np.float32(0.5), np.float32(10.0), 100.0, 0.5)
    assert abs(float(m) - 0.25) < 1e-6
    over, _, _ = apply_bound("max_uncertainty_m", 0.2, sig, d, (100.0, 0.5, 0.0))
    assert list(over) == [True, True, False, False, False]


def test_a_calibrated_sigma_covers_68_percent_and_ranks_errors():
    rng = np.random.default_rng(0)
    true_sigma = rng.uniform(0.2, 5.0, 200_000)
    err = np.abs(rng.normal(0, true_sigma))
    gt = rng.uniform(5, 150, err.size)
    f = figures(err, true_sigma, gt)
    assert abs(f["coverage"]["1"] - 0.683) < 0.01 and abs(f["coverage"]["2"] - 0.954) < 0.01
    assert f["density"]["0.5"]["epe"] < 0.6 * f["density"]["1.0"]["epe"]
    assert f["aurg"] > 0.5 and f["ause"] > 0
    # a σ of noise ranks nothing: no gain over random removal
    noise = figures(err, rng.uniform(0.2, 5.0, err.size), gt)
    assert abs(noise["aurg"]) < 0.05 and noise["ause"] > f["ause"]
    # twice the σ needs half the scale
    assert abs(fit_scale(err, 2 * true_sigma) - 0.5) < 0.02
