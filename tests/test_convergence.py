"""Convergence analysis of training curves (paper Fig. 3) on synthetic curves with a known
answer: running mean, plateau, band entry (reach) and convergence iteration."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from analysis import convergence as cv


def test_running_mean_trailing_and_nan_aware() -> None:
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    np.testing.assert_allclose(cv.running_mean(x, 2), [1.0, 1.5, 2.5, 3.5, 4.5])
    np.testing.assert_allclose(cv.running_mean(x, 1), x)
    np.testing.assert_allclose(cv.running_mean(x, 10), [1.0, 1.5, 2.0, 2.5, 3.0])
    y = cv.running_mean(np.array([math.nan, math.nan, 2.0, math.nan, 4.0]), 2)
    np.testing.assert_allclose(y, [math.nan, math.nan, 2.0, 2.0, 4.0])
    with pytest.raises(ValueError, match="window"):
        cv.running_mean(x, 0)


def test_plateau_is_mean_of_the_tail() -> None:
    curve = np.r_[np.zeros(90), np.full(10, 3.0)]
    assert cv.plateau(curve, window=1) == pytest.approx(3.0)  # last 10 % of 100
    assert cv.plateau(curve, window=1, tail=0.2) == pytest.approx(1.5)
    assert math.isnan(cv.plateau(np.full(5, math.nan)))


def test_band_half_width() -> None:
    m, p, half = cv.band(np.full(20, 2.0))
    assert p == 2.0 and half == pytest.approx(0.1)  # 5 % of |P|
    _, p0, half0 = cv.band(np.r_[np.ones(10), np.zeros(90)])
    assert p0 == 0.0 and half0 == pytest.approx(0.05)  # zero plateau: 5 % of the range
    assert cv.band(np.full(5, math.nan)) is None


def test_convergence_and_reach_on_known_curves() -> None:
    t = np.arange(1, 401)
    exp_curve = 1.0 - np.exp(-t / 40.0)  # |m - P| <= 0.05 P from t = 40 ln 20 ≈ 120
    it = cv.convergence_iteration(exp_curve)
    assert it == cv.reach_iteration(exp_curve)
    p = cv.plateau(exp_curve)
    assert abs(exp_curve[it - 1] - p) <= 0.05 * p < abs(exp_curve[it - 2] - p)
    assert 115 <= it <= 125
    assert cv.convergence_iteration(np.full(100, 0.5), window=5) == 1
    step = np.r_[np.zeros(50), np.ones(50)]
    assert cv.convergence_iteration(step) == 51
    assert cv.reach_iteration(step) == 51
    # enters the band at 11, leaves it at 41..45, stays from 46 on
    blip = np.r_[np.zeros(10), np.ones(30), np.zeros(5), np.ones(55)]
    assert cv.reach_iteration(blip) == 11
    assert cv.convergence_iteration(blip) == 46
    # a window smooths the step: the trailing mean of 4 reaches 1 at iteration 54
    assert cv.convergence_iteration(step, window=4) == 54
    assert cv.convergence_iteration(np.r_[np.ones(99), 0.0]) is None
    assert cv.convergence_iteration(np.full(10, math.nan)) is None
    assert cv.reach_iteration(np.full(10, math.nan)) is None


def test_reward_curve_reindexes_missing_iterations() -> None:
    log = pd.DataFrame({"iteration": [1, 2, 4], "ep_reward_mean": [0.1, 0.2, 0.4]})
    np.testing.assert_allclose(cv.reward_curve(log, 5), [0.1, 0.2, math.nan, 0.4, math.nan])


def test_mean_band_student_t() -> None:
    curves = np.array([[1.0, 2.0, 3.0], [3.0, 2.0, math.nan]])
    mean, lo, hi = cv.mean_band(curves)
    np.testing.assert_allclose(mean, [2.0, 2.0, 3.0])
    # two seeds: half-width t(0.975, 1) · sd / sqrt(2) = 12.706 · sqrt(2) / sqrt(2)
    assert hi[0] - mean[0] == pytest.approx(12.7062, rel=1e-4)
    assert hi[1] == lo[1] == 2.0
    assert math.isnan(lo[2]) and math.isnan(hi[2])  # one seed: no interval


def test_convergence_summary() -> None:
    curves = {"lstm": np.vstack([np.r_[np.zeros(50), np.ones(50)]] * 2),
              "transformer": np.vstack([np.r_[np.ones(99), 0.0]] * 2)}
    s = cv.convergence_summary(curves, window=1, claim_iterations=60)
    assert s["lstm"]["convergence_iteration_mean_curve"] == 51
    assert s["lstm"]["convergence_iteration_per_seed"] == [51, 51]
    assert s["lstm"]["reach_iteration_per_seed"] == [51, 51]
    assert s["lstm"]["plateau_reward"] == pytest.approx(1.0)
    assert s["lstm"]["initial_reward"] == pytest.approx(0.0)
    assert s["lstm"]["within_paper_claim"] is True
    assert s["transformer"]["convergence_iteration_mean_curve"] is None
    assert s["transformer"]["within_paper_claim"] is False
    assert "window 7" in cv.definition(7) and cv.default_window(2000) == 100
    assert cv.default_window(30) == 5
