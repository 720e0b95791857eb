"""Confidence intervals, controller summaries and comparisons (analysis.stats)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pandas as pd
import pytest
from scipy.stats import binom, binomtest

from analysis.stats import (
    CLUSTER_METHOD,
    IID_METHOD,
    bootstrap_mean_ci,
    bootstrap_one_sided_p,
    bootstrap_p_value,
    clopper_pearson_ci,
    cluster_bootstrap_mean_ci,
    cluster_bootstrap_means,
    compare,
    controller_summary,
    holm,
    mcnemar_exact,
    paired_comparison,
    sorted_controllers,
    summary_layout,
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
        cp = clopper_pearson_ci(int(g["woke"].sum()), 12)
        assert (row["wake_rate_cp_lo"], row["wake_rate_cp_hi"]) == cp
        # the reported interval is the union of the clustered and the exact one
        assert row["wake_rate_lo"] == min(cp[0], row["wake_rate_cluster_lo"])
        assert row["wake_rate_hi"] == max(cp[1], row["wake_rate_cluster_hi"])
        assert row["ci_method"] == CLUSTER_METHOD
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


# ------------------------------------------------------------- two-way cluster bootstrap
def _crossed(rng: np.random.Generator, n_r: int = 10, n_c: int = 10, mu: float = 1.0,
             sd: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> tuple[np.ndarray, ...]:
    """y = mu + a_setting + b_seed + e on a full n_r x n_c crossed table."""
    st = np.repeat(np.arange(n_r), n_c)
    se = np.tile(np.arange(n_c), n_r)
    y = (mu + rng.normal(0, sd[0], n_r)[st] + rng.normal(0, sd[1], n_c)[se]
         + rng.normal(0, sd[2], n_r * n_c))
    return y, st, se


def test_cluster_bootstrap_covers_crossed_mean_and_iid_does_not() -> None:
    """200 simulated 10 x 10 crossed tables, 400 replicates each: the two-way cluster
    interval covers the true mean near 95 %, the i.i.d. bootstrap far less often."""
    rng = np.random.default_rng(2024)
    n_sim, mu = 200, 1.0
    hit_cluster = hit_iid = 0
    for _ in range(n_sim):
        y, st, se = _crossed(rng, mu=mu)
        b = cluster_bootstrap_means(y, st, se, 400, rng)
        lo, hi = np.quantile(b, [0.025, 0.975])
        hit_cluster += lo <= mu <= hi
        b = cluster_bootstrap_means(y, None, np.zeros(y.size), 400, rng)  # trips i.i.d.
        lo, hi = np.quantile(b, [0.025, 0.975])
        hit_iid += lo <= mu <= hi
    assert 0.90 <= hit_cluster / n_sim <= 0.99
    assert hit_iid / n_sim < 0.80


def test_cluster_bootstrap_matches_exhaustive_enumeration() -> None:
    """3 settings x 2 seeds (one cell empty, one with a NaN trip): every one of the
    3^3 * 2^2 equally likely resamples enumerated; the exact bootstrap distribution's mean
    and variance match the vectorised implementation's large-B estimate."""
    y = np.array([1.0, 4.0, 2.0, 7.0, 3.0, np.nan])
    st = np.array([0, 0, 1, 1, 2, 2])
    se = np.array([0, 1, 0, 1, 0, 1])
    keep = ~np.isnan(y)
    exact = []
    for rs in itertools.product(range(3), repeat=3):
        for cs in itertools.product(range(2), repeat=2):
            vals = [y[i] for r in rs for c in cs for i in np.flatnonzero(keep)
                    if st[i] == r and se[i] == c]
            exact.append(np.mean(vals) if vals else math.nan)
    exact = np.array(exact)  # NaN where every resampled pair is an empty cell
    boot = cluster_bootstrap_means(y, st, se, 200_000, np.random.default_rng(1))
    assert np.isnan(boot).mean() == pytest.approx(np.isnan(exact).mean(), abs=0.005)
    boot, exact = boot[~np.isnan(boot)], exact[~np.isnan(exact)]
    assert boot.mean() == pytest.approx(exact.mean(), abs=0.01)
    assert boot.var() == pytest.approx(exact.var(), rel=0.02)
    # the support is the enumerated one
    assert set(np.round(np.unique(boot), 9)) <= set(np.round(exact, 9))


def test_cluster_bootstrap_degenerates_to_iid_and_is_seeded() -> None:
    x = np.arange(12.0) ** 1.5
    # one setting, one trip per seed: the i.i.d. bootstrap with the same random stream
    one = cluster_bootstrap_mean_ci(x, np.zeros(12), np.arange(12), n_boot=500, seed=4)
    assert one == pytest.approx(bootstrap_mean_ci(x, n_boot=500, seed=4))
    st, se = np.repeat(np.arange(3), 4), np.tile(np.arange(4), 3)
    assert cluster_bootstrap_mean_ci(x, st, se, seed=2) == cluster_bootstrap_mean_ci(
        x, st, se, seed=2)
    assert cluster_bootstrap_mean_ci([np.nan, 2.0], [0, 1], [0, 1])[1:] != (2.0, 2.0)
    assert math.isnan(cluster_bootstrap_mean_ci([np.nan, 2.0], [0, 1], [0, 1])[1])


def test_controller_summary_without_keys_is_iid() -> None:
    res = make_results().drop(columns=["setting", "seed"])
    s = controller_summary(res, n_boot=300)
    assert (s["ci_method"] == IID_METHOD).all()


def test_bootstrap_p_values() -> None:
    assert bootstrap_p_value(np.zeros(99)) == 1.0  # a tie
    assert bootstrap_p_value(np.ones(99)) == pytest.approx(2 / 100)
    b = np.r_[-np.ones(10), np.ones(90)]
    assert bootstrap_p_value(b) == pytest.approx(2 * 11 / 101)
    assert bootstrap_one_sided_p(b, 0.0, "greater") == pytest.approx(11 / 101)
    assert bootstrap_one_sided_p(b, 0.0, "less") == pytest.approx(91 / 101)
    assert math.isnan(bootstrap_p_value(np.array([np.nan])))


def test_mcnemar_exact_small_table() -> None:
    # 10 trips: a only 1 on 6, b only 1 on 1, both 1 on 2, neither on 1
    a = np.array([1, 1, 1, 1, 1, 1, 0, 1, 1, 0], dtype=bool)
    b = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1, 0], dtype=bool)
    n10, n01, p = mcnemar_exact(a, b)
    assert (n10, n01) == (6, 1)
    # by hand: 2 * P(X <= 1), X ~ Bin(7, 1/2) = 2 * (1 + 7) / 128
    assert p == pytest.approx(16 / 128)
    assert p == pytest.approx(binomtest(6, 7, 0.5).pvalue)
    assert mcnemar_exact(a, a)[2] == 1.0


def test_holm_hand_computed() -> None:
    p = [0.01, 0.04, 0.03, 0.005]
    # sorted 0.005, 0.01, 0.03, 0.04 -> x4, x3, x2, x1 = 0.02, 0.03, 0.06, 0.04 -> running
    # max 0.02, 0.03, 0.06, 0.06; back in input order:
    np.testing.assert_allclose(holm(p), [0.03, 0.06, 0.06, 0.02])
    np.testing.assert_allclose(holm([0.5, np.nan, 0.9]), [1.0, np.nan, 1.0])
    assert holm([]).size == 0


def test_paired_comparison_clustered() -> None:
    res = make_results()
    c = paired_comparison(res, "Actn2", "Actn8", "late_rate", n_boot=2000)
    assert c.n_pairs == 12 and c.lo < c.diff < c.hi and c.lo > 0 and c.p < 0.01
    w = paired_comparison(res, "Actn8", "Actn2", "woke", n_boot=2000)
    k = int(res[res.controller == "Actn8"]["woke"].sum())
    assert w.diff == pytest.approx(k / 12)
    assert w.p_mcnemar == pytest.approx(binomtest(k, k, 0.5).pvalue)
    assert w.p == max(w.p_mcnemar, w.p_bootstrap) and "McNemar" in w.method
    tie = paired_comparison(res.assign(woke=False), "Actn8", "Actn2", "woke", n_boot=200)
    assert tie.diff == 0 and tie.p == 1.0
    assert set(c.row()) >= {"metric", "a", "b", "n_pairs", "diff", "lo", "hi", "p", "method"}
    with pytest.raises(ValueError):
        paired_comparison(res, "Actn2", "Actn2", "late_rate")


def test_controller_summary_columns_come_from_the_metric_table() -> None:
    """The summary's columns, in order, as the metric table lays them out."""
    s = controller_summary(make_results(), n_boot=100)
    head = ["controller", "n_trips", "n_training_seeds", "ci_method", "late_rate_mean",
            "late_rate_lo", "late_rate_hi", "n_woke", "wake_rate", "wake_rate_lo",
            "wake_rate_hi", "wake_rate_cluster_lo", "wake_rate_cluster_hi", "wake_rate_cp_lo",
            "wake_rate_cp_hi"]
    tail = ["n_good", "n_acceptable", "n_poor", "decision_time_ms_mean",
            "decision_time_ms_max", "shield_intervention_rate", "shield_infeasible"]
    cols = list(s.columns)
    assert cols[:len(head)] == head and cols[-len(tail):] == tail
    # between them: each further "ci" metric's mean/lo/hi and each "rate" metric's columns,
    # in the metric table's order (summary_layout)
    before, _ = summary_layout()
    middle = []
    for m in before[2:]:
        if m.summary == "rate":
            r = m.rate_name or f"{m.name}_rate"
            middle += [f"n_{m.name}", *(f"{r}{x}" for x in ("", "_lo", "_hi", "_cluster_lo",
                                                            "_cluster_hi", "_cp_lo", "_cp_hi"))]
        else:
            middle += [f"{m.name}_{x}" for x in ("mean", "lo", "hi")]
    assert cols[len(head):-len(tail)] == middle
    for name in ("late_rate_route", "rel_max_movement", "accumulated_reward", "rms_jerk_mps3",
                 "iso_awv_mps2"):
        assert f"{name}_mean" in middle
    assert "early_end_rate_cp_hi" in middle
    assert (s["n_training_seeds"] == 1).all()
    with pytest.raises(ValueError, match=r"lacks column\(s\) \['rel_max_movement'\]"):
        controller_summary(make_results().drop(columns=["rel_max_movement"]), n_boot=10)
