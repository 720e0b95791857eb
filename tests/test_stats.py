"""Confidence intervals, controller summaries and comparisons (analysis.stats)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy.stats import binom

from analysis.stats import (
    bootstrap_mean_ci,
    clopper_pearson_ci,
    compare,
    controller_summary,
    sorted_controllers,
)


@pytest.mark.parametrize(
    ("k", "n", "lo", "hi"),
    [
        (0, 10, 0.0, 0.3085),  # 1 - 0.025^(1/10)
        (10, 10, 0.6915, 1.0),
        (5, 10, 0.1871, 0.8129),
        (1, 10, 0.0025, 0.4450),
        (3, 20, 0.0321, 0.3789),
    ],
)
def test_clopper_pearson_known_values(k: int, n: int, lo: float, hi: float) -> None:
    got = clopper_pearson_ci(k, n)
    assert got[0] == pytest.approx(lo, abs=1e-4)
    assert got[1] == pytest.approx(hi, abs=1e-4)


def test_clopper_pearson_closed_form_at_zero() -> None:
    for n in (1, 5, 37):
        assert clopper_pearson_ci(0, n)[1] == pytest.approx(1 - 0.025 ** (1 / n), rel=1e-10)
    assert clopper_pearson_ci(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        clopper_pearson_ci(4, 3)


@pytest.mark.parametrize("p", [0.05, 0.3, 0.5])
def test_clopper_pearson_coverage(p: float) -> None:
    """Seeded simulation: the interval covers the true rate in >= 95 % of 4000 draws."""
    n = 15
    rng = np.random.default_rng(123)
    ks = rng.binomial(n, p, size=4000)
    table = [clopper_pearson_ci(k, n) for k in range(n + 1)]
    covered = np.mean([table[k][0] <= p <= table[k][1] for k in ks])
    assert covered >= 0.95
    # and the exact coverage (sum of binomial pmf over covering k) agrees
    exact = sum(binom.pmf(k, n, p) for k in range(n + 1) if table[k][0] <= p <= table[k][1])
    assert exact >= 0.95


def test_bootstrap_ci_contains_true_mean_mostly() -> None:
    rng = np.random.default_rng(7)
    true_mean = 1.0
    hits = 0
    reps = 200
    for r in range(reps):
        x = rng.exponential(true_mean, size=40)  # skewed, like late rates
        m, lo, hi = bootstrap_mean_ci(x, n_boot=2000, seed=r)
        assert lo <= m <= hi
        hits += lo <= true_mean <= hi
    assert hits / reps >= 0.88  # percentile bootstrap: close to nominal at n = 40


def test_bootstrap_ci_nan_and_degenerate() -> None:
    m, lo, hi = bootstrap_mean_ci([1.0, np.nan, 3.0, np.nan])
    assert m == 2.0 and 1.0 <= lo <= hi <= 3.0
    m, lo, hi = bootstrap_mean_ci([2.5, np.nan])
    assert m == 2.5 and math.isnan(lo) and math.isnan(hi)
    assert all(math.isnan(v) for v in bootstrap_mean_ci([np.nan]))
    assert bootstrap_mean_ci([4.0, 4.0, 4.0]) == (4.0, 4.0, 4.0)
    # seeded: the same call gives the same interval
    x = np.arange(10.0)
    assert bootstrap_mean_ci(x, seed=3) == bootstrap_mean_ci(x, seed=3)


def make_results() -> pd.DataFrame:
    rng = np.random.default_rng(0)
    # a per-trip effect shared by all controllers (the same setting and seed make the
    # same traffic): what pairing removes
    shared = {(st, sd): 0.4 * rng.random() for st in range(3) for sd in range(4)}
    rows = []
    for ctrl, late, move, woke_p in (("Actn8", 0.2, 0.9, 0.7), ("Actn2", 1.6, 0.3, 0.0),
                                     ("LSTM", 0.5, 0.35, 0.1)):
        for setting in range(3):
            for seed in range(4):
                rows.append({
                    "controller": ctrl, "setting": setting, "seed": seed,
                    "late_rate": late + 0.05 * rng.normal() + shared[setting, seed],
                    "rel_max_movement": move + 0.05 * rng.normal(),
                    "woke": bool(rng.random() < woke_p),
                    "rms_jerk_mps3": 0.5, "iso_awv_mps2": 0.2,
                    "decision_time_ms_mean": 1.0 + seed, "decision_time_ms_max": 2.0 + seed,
                })
    return pd.DataFrame(rows)


def test_controller_summary() -> None:
    res = make_results()
    s = controller_summary(res, n_boot=1000)
    assert list(s["controller"]) == ["Actn2", "Actn8", "LSTM"]
    assert (s["n_trips"] == 12).all()
    for _, row in s.iterrows():
        g = res[res["controller"] == row["controller"]]
        assert row["late_rate_mean"] == pytest.approx(g["late_rate"].mean())
        assert row["late_rate_lo"] <= row["late_rate_mean"] <= row["late_rate_hi"]
        assert row["n_woke"] == g["woke"].sum()
        assert (row["wake_rate_lo"], row["wake_rate_hi"]) == clopper_pearson_ci(
            int(g["woke"].sum()), 12)
        assert row["n_good"] + row["n_acceptable"] + row["n_poor"] == 12
        assert row["decision_time_ms_max"] == 5.0
        assert row["decision_time_ms_mean"] == pytest.approx(2.5)
    assert s.set_index("controller").loc["Actn2", "n_woke"] == 0


def test_compare_paired_and_unpaired() -> None:
    res = make_results()
    c = compare(res, "Actn2", "Actn8", "late_rate", n_boot=2000)
    assert c["paired"] is True and c["n_a"] == c["n_b"] == 12
    ga = res[res["controller"] == "Actn2"]["late_rate"].mean()
    gb = res[res["controller"] == "Actn8"]["late_rate"].mean()
    assert c["diff"] == pytest.approx(ga - gb)
    assert c["lo"] < c["diff"] < c["hi"] and c["lo"] > 0  # Actn2 clearly later
    # drop one Actn8 trip: keys differ -> unpaired, same means on what remains
    res2 = res.drop(index=res[res["controller"] == "Actn8"].index[0])
    u = compare(res2, "Actn2", "Actn8", "late_rate", n_boot=2000)
    assert u["paired"] is False and (u["n_a"], u["n_b"]) == (12, 11)
    assert u["lo"] < u["diff"] < u["hi"]
    # pairing removes the shared per-setting offset: the paired interval is narrower
    # than the unpaired one on the same data
    no_keys = res.drop(columns=["setting", "seed"])
    un = compare(no_keys, "Actn2", "Actn8", "late_rate", n_boot=2000)
    assert un["paired"] is False
    assert (c["hi"] - c["lo"]) < (un["hi"] - un["lo"])
    # booleans compare as proportions
    w = compare(res, "Actn8", "Actn2", "woke", n_boot=500)
    assert w["diff"] == pytest.approx(res[res.controller == "Actn8"]["woke"].mean())
    with pytest.raises(ValueError):
        compare(res, "Actn2", "nope", "late_rate")


def test_sorted_controllers_natural_order() -> None:
    assert sorted_controllers(["fixed10", "fixed2", "LSTM", "fixed2", "Actn8"]) == [
        "Actn8", "fixed2", "fixed10", "LSTM"]
