"""The three-factor (setting × trip seed × training seed) cluster bootstrap (analysis.stats):
coverage on crossed data with a training-seed effect, exactness on a tiny table, and its use
in controller_summary / paired_comparison for an agent pooled over its training seeds."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pandas as pd
import pytest

from analysis.labels import pool_training_seeds, seed_label
from analysis.stats import (
    CLUSTER_METHOD,
    THREE_WAY_METHOD,
    cluster_bootstrap_means,
    compare,
    controller_summary,
    crossed_bootstrap_means,
    paired_comparison,
    per_seed_summary,
)

#: y = MU + a_setting + b_seed + g_training_seed + e; the random effects' SDs.
MU = 1.0
SD = (0.5, 0.5, 1.0, 2.0)


def _grid(n_r: int, n_c: int, n_t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    st, se, ts = np.meshgrid(np.arange(n_r), np.arange(n_c), np.arange(n_t), indexing="ij")
    return st.ravel(), se.ravel(), ts.ravel()


def test_three_factor_interval_covers_and_two_factor_under_covers() -> None:
    """500 simulated fully crossed 10 settings × 10 trip seeds × 10 training seeds tables,
    400 resamples each, every generator seeded.

    How the sizes were chosen: with 500 simulations the binomial standard error of a
    coverage near 0.95 is ≈ 0.010, so the band 0.92–0.98 is ±2–3 standard errors wide —
    narrow enough to catch a method that drops a variance component, wide enough that the
    Monte Carlo noise of a correct one stays inside. A 3000-simulation run of the same
    design (not part of the test) gave 0.942 for the three-factor interval and 0.745 for
    the two-factor one. 400 resamples per interval keep the 2.5 % / 97.5 % percentiles
    stable to a few hundredths of an SD and the test at about a second. Ten training seeds
    (not the reproduction's three) because the percentile bootstrap of a factor with L
    levels shrinks its variance by (L − 1)/L, so three seeds under-cover by design; the
    cell noise (SD 2) is large enough that the pigeonhole bootstrap's mild over-counting of
    it (Owen 2007) offsets that shrinkage. The two-factor bootstrap on the same rows ignores
    the training-seed variance (1/10 of 1.0², the largest part of the mean's variance) and
    under-covers.
    """
    rng = np.random.default_rng(20240611)
    n_sim, n_boot = 500, 400
    st, se, ts = _grid(10, 10, 10)
    hit3 = hit2 = 0
    for _ in range(n_sim):
        y = (MU + rng.normal(0, SD[0], 10)[st] + rng.normal(0, SD[1], 10)[se]
             + rng.normal(0, SD[2], 10)[ts] + rng.normal(0, SD[3], st.size))
        lo, hi = np.quantile(cluster_bootstrap_means(y, st, se, n_boot, rng,
                                                     training_seeds=ts), [0.025, 0.975])
        hit3 += lo <= MU <= hi
        lo, hi = np.quantile(cluster_bootstrap_means(y, st, se, n_boot, rng), [0.025, 0.975])
        hit2 += lo <= MU <= hi
    assert 0.92 <= hit3 / n_sim <= 0.98
    assert hit2 / n_sim < 0.85


def test_three_factor_matches_exhaustive_enumeration() -> None:
    """2 settings × 2 seeds × 2 training seeds (one NaN row): all 2²·2²·2² equally likely
    resamples enumerated; the vectorised bootstrap's large-B mean and variance match."""
    st, se, ts = _grid(2, 2, 2)
    y = np.array([1.0, 5.0, 2.0, 3.0, 8.0, np.nan, 4.0, 0.5])
    exact = []
    for rs, cs, tt in itertools.product(itertools.product(range(2), repeat=2), repeat=3):
        vals = [y[i] for r in rs for c in cs for t in tt for i in range(8)
                if (st[i], se[i], ts[i]) == (r, c, t) and not math.isnan(y[i])]
        exact.append(np.mean(vals) if vals else math.nan)
    exact = np.array(exact)
    boot = crossed_bootstrap_means(y, [st, se, ts], 200_000, np.random.default_rng(3))
    assert np.isnan(boot).mean() == pytest.approx(np.isnan(exact).mean(), abs=0.005)
    boot, exact = boot[~np.isnan(boot)], exact[~np.isnan(exact)]
    assert boot.mean() == pytest.approx(exact.mean(), abs=0.01)
    assert boot.var() == pytest.approx(exact.var(), rel=0.02)
    assert set(np.round(np.unique(boot), 9)) <= set(np.round(exact, 9))
    # seeded: the same generator seed gives the same replicates
    a = crossed_bootstrap_means(y, [st, se, ts], 50, np.random.default_rng(9))
    np.testing.assert_array_equal(a, crossed_bootstrap_means(y, [st, se, ts], 50,
                                                             np.random.default_rng(9)))
    with pytest.raises(ValueError, match="n_boot must be >= 1, got 0"):
        crossed_bootstrap_means(y, [st], 0, np.random.default_rng(0))


def _pooled_table(seed: int = 0, n: int = 6, n_seeds: int = 3) -> pd.DataFrame:
    """A baseline ``base`` and an agent ``AG`` with ``n_seeds`` training seeds (row labels
    ``AG``, ``AG.seed1``, …) on n × n crossed trips; the agent's training seeds differ by a
    large offset (0, +0.6, −0.6 on the late rate)."""
    rng = np.random.default_rng(seed)
    a, b = rng.normal(0, 0.2, n), rng.normal(0, 0.2, n)
    offsets = [0.0, 0.6, -0.6, 0.3][:n_seeds]
    rows = []
    for st in range(n):
        for sd in range(n):
            common = {"setting": st, "seed": sd, "rel_max_movement": 0.5}
            rows.append(common | {"controller": "base", "late_rate": 1.0 + a[st] + b[sd]
                                  + 0.05 * rng.normal(), "woke": bool(rng.random() < 0.5)})
            for t, off in enumerate(offsets):
                rows.append(common | {"controller": seed_label("AG", t),
                                      "late_rate": 0.5 + off + a[st] + b[sd]
                                      + 0.05 * rng.normal(),
                                      "woke": bool(rng.random() < 0.2)})
    return pd.DataFrame(rows)


def test_controller_summary_pools_training_seeds_three_way() -> None:
    raw = _pooled_table()
    pooled = pool_training_seeds(raw)
    s = controller_summary(pooled, n_boot=2000).set_index("controller")
    assert s.loc["AG", "ci_method"] == THREE_WAY_METHOD
    assert s.loc["base", "ci_method"] == CLUSTER_METHOD
    assert (s.loc["AG", "n_trips"], s.loc["AG", "n_training_seeds"]) == (108, 3)
    assert s.loc["base", "n_training_seeds"] == 1
    ag = pooled[pooled.controller == "AG"]
    assert s.loc["AG", "late_rate_mean"] == pytest.approx(ag.late_rate.mean())
    # the interval carries the training-seed spread (offsets ±0.6): much wider than the
    # two-way interval of the same rows with the training seeds ignored
    two_way = controller_summary(pooled.drop(columns="training_seed"), n_boot=2000)
    two_way = two_way.set_index("controller").loc["AG"]
    width3 = s.loc["AG", "late_rate_hi"] - s.loc["AG", "late_rate_lo"]
    assert width3 > 2 * (two_way.late_rate_hi - two_way.late_rate_lo)
    # per-seed values stay available: each seed's own two-way summary
    per = per_seed_summary(pooled, n_boot=500).set_index("controller")
    assert list(per.index) == ["AG", "AG.seed1", "AG.seed2", "base"]
    assert list(per["agent"]) == ["AG", "AG", "AG", "base"]
    assert list(per["training_seed"]) == [0, 1, 2, 0]
    assert (per["ci_method"] == CLUSTER_METHOD).all() and (per["n_trips"] == 36).all()
    for label in ("AG", "AG.seed1", "AG.seed2"):
        assert per.loc[label, "late_rate_mean"] == pytest.approx(
            raw[raw.controller == label].late_rate.mean())
    # the unpooled table summarises seed rows as they are (and gives the same numbers)
    direct = controller_summary(raw, n_boot=500).set_index("controller")
    assert direct.loc["AG.seed1", "late_rate_lo"] == per.loc["AG.seed1", "late_rate_lo"]


def test_paired_comparison_with_a_pooled_side() -> None:
    pooled = pool_training_seeds(_pooled_table())
    c = paired_comparison(pooled, "AG", "base", "late_rate", n_boot=2000)
    assert (c.training_seeds_a, c.training_seeds_b, c.n_pairs) == (3, 1, 36)
    ag, base = pooled[pooled.controller == "AG"], pooled[pooled.controller == "base"]
    assert c.diff == pytest.approx(ag.late_rate.mean() - base.late_rate.mean())
    assert "training seed of AG" in c.method
    # the same rows with training seeds ignored (each of AG's values paired with base's):
    # the two-way interval is far narrower than the three-way one
    flat = pooled.assign(seed=pooled.seed + 100 * pooled.training_seed).drop(
        columns="training_seed")
    base_rows = [flat[flat.controller == "base"].assign(seed=lambda d, k=k: d.seed + 100 * k)
                 for k in (1, 2)]
    flat = pd.concat([flat, *base_rows])
    c2 = paired_comparison(flat, "AG", "base", "late_rate", n_boot=2000)
    assert c2.diff == pytest.approx(c.diff)
    assert (c.hi - c.lo) > 2 * (c2.hi - c2.lo)
    # 0/1 metric: no McNemar test on pooled pairs (not independent)
    w = paired_comparison(pooled, "AG", "base", "woke", n_boot=500)
    assert math.isnan(w.p_mcnemar) and w.p == w.p_bootstrap and "no McNemar" in w.method
    # both sides pooled: every combination of the two agents' training seeds per trip
    two = pd.concat([pooled, pooled[pooled.controller == "AG"].assign(
        controller="AH", late_rate=lambda d: d.late_rate + 0.1)])
    c3 = paired_comparison(two, "AH", "AG", "late_rate", n_boot=500)
    assert (c3.training_seeds_a, c3.training_seeds_b) == (3, 3)
    assert c3.diff == pytest.approx(0.1)
    # compare() pairs a pooled agent too
    assert compare(pooled, "AG", "base", "late_rate", n_boot=500)["paired"] is True


def test_paired_comparison_does_not_depend_on_row_order() -> None:
    pooled = pool_training_seeds(_pooled_table())
    shuffled = pooled.sample(frac=1.0, random_state=5)
    a = paired_comparison(pooled, "AG", "base", "late_rate", n_boot=1000)
    b = paired_comparison(shuffled, "AG", "base", "late_rate", n_boot=1000)
    assert (a.diff, a.lo, a.hi, a.p) == (b.diff, b.lo, b.hi, b.p)
    np.testing.assert_array_equal(a.boot, b.boot)
