"""Statistics over trips: confidence intervals, per-controller summaries, paired comparisons.

The comparison's trips are *crossed*: every controller drives every (traffic setting, trip
seed) pair, and trips that share a setting share its traffic parameters while trips that
share a seed share its route, traffic draws and sensor noise. Trips are therefore not
independent, and an interval that resamples trips is too narrow. Methods:

* **Means** (late rate, relative movement, jerk, ISO a_v, and wake-up rates, which are
  means of 0/1) — the two-way cluster ("pigeonhole") bootstrap for crossed random effects
  (A. B. Owen, "The pigeonhole bootstrap", Ann. Appl. Stat. 1(2), 2007; P. McCullagh,
  "Resampling and exchangeable arrays", Bernoulli 6(2), 2000): settings and seeds are
  resampled independently with replacement and the replicate is the mean of the cells of
  every resampled (setting, seed) pair, each counted with multiplicity (times drawn as a
  setting) × (times drawn as a seed). Percentile interval of the replicates. Owen shows
  this bootstrap's variance is mildly conservative (it over-counts the cell noise) while
  resampling trips alone misses the setting and seed variance components. Without trip
  keys, each row is its own cluster: the ordinary percentile bootstrap (Efron &
  Tibshirani, *An Introduction to the Bootstrap*, 1993, ch. 13).
* **Wake-up rates** additionally keep the exact Clopper–Pearson interval (Clopper &
  Pearson, Biometrika 26, 1934) as a labelled secondary column; it assumes independent
  trips but stays meaningful at 0/n and n/n, where every bootstrap collapses to a point.
* **Paired differences** between two controllers on the same trips — the mean per-trip
  difference with the same two-way cluster bootstrap of the differences; for wake-ups
  also McNemar's exact test (a binomial test on the discordant pairs, ``scipy.stats.
  binomtest``).
* **Bootstrap p-value** of a difference (:func:`bootstrap_p_value`): two-sided,
  ``p = min(1, 2 · min(P*(d* ≤ 0), P*(d* ≥ 0)))`` with ``+1`` in numerator and
  denominator (Davison & Hinkley, *Bootstrap Methods and their Application*, 1997, §4.4),
  so it is never exactly 0. It is below α about exactly when the percentile interval at
  level 1 − α excludes 0.
* **Holm's step-down correction** (S. Holm, Scand. J. Stat. 6, 1979) for a family of
  tests (:func:`holm`); controls the family-wise error rate under any dependence.

Results tables (one row per trip) are expected to carry ``controller``, the metrics
of :func:`analysis.metrics.trip_metrics` and, for clustering and pairing, the trip keys
``setting`` and ``seed``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, fields

import numpy as np
import pandas as pd
from scipy.stats import beta, binomtest

from analysis import metrics
from analysis.labels import (
    TRAINING_SEED,
    pool_training_seeds,
    seed_label,
    seed_of_label,
    training_seeds,
)
from analysis.metrics import class_column

#: Cap on the number of resampled values held in memory at once by the bootstrap.
_BOOT_CHUNK_VALUES = 2_000_000

#: Bootstrap defaults.
DEFAULT_LEVEL = 0.95
DEFAULT_N_BOOT = 10_000

#: Trip keys of the crossed design: (traffic setting, trip seed).
TRIP_KEYS = ("setting", "seed")

#: ``ci_method`` of :func:`controller_summary` with and without the trip keys.
CLUSTER_METHOD = "two-way cluster bootstrap (setting x seed)"
#: ``ci_method`` of a controller pooled over its training seeds.
THREE_WAY_METHOD = "three-way cluster bootstrap (setting x seed x training seed)"
IID_METHOD = "percentile bootstrap (trips i.i.d.)"

CLASSES = ("good", "acceptable", "poor")


def _check_level(level: float) -> float:
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    return (1.0 - level) / 2.0


def clopper_pearson_ci(k: int, n: int, level: float = DEFAULT_LEVEL) -> tuple[float, float]:
    """Exact (Clopper–Pearson) two-sided interval for a binomial proportion k/n.

    ``lo = Beta(α/2; k, n−k+1)`` (0 when k = 0), ``hi = Beta(1−α/2; k+1, n−k)`` (1 when
    k = n), with α = 1 − level. For n = 0 there is no information: (0, 1).
    """
    half_alpha = _check_level(level)
    k, n = int(k), int(n)
    if n < 0 or not 0 <= k <= max(n, 0):
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return 0.0, 1.0
    lo = 0.0 if k == 0 else float(beta.ppf(half_alpha, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1.0 - half_alpha, k + 1, n - k))
    return lo, hi


def _bootstrap_means(x: np.ndarray, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """``n_boot`` means of resamples (with replacement) of ``x``, in memory-bounded chunks."""
    n = x.size
    rows_per_chunk = max(1, _BOOT_CHUNK_VALUES // n)
    means = np.empty(n_boot)
    for start in range(0, n_boot, rows_per_chunk):
        stop = min(n_boot, start + rows_per_chunk)
        idx = rng.integers(0, n, size=(stop - start, n))
        means[start:stop] = x[idx].mean(axis=1)
    return means


def _clean(x: Iterable[float] | np.ndarray | pd.Series) -> np.ndarray:
    """Values of ``x`` as a flat float array with NaNs (and None) dropped."""
    if isinstance(x, pd.Series):
        arr = x.astype(float).to_numpy()
    else:
        arr = np.asarray(x if isinstance(x, np.ndarray) else list(x), dtype=float).ravel()
    return arr[~np.isnan(arr)]


def bootstrap_mean_ci(
    x: Iterable[float] | np.ndarray | pd.Series,
    level: float = DEFAULT_LEVEL,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Sample mean of ``x`` with an i.i.d. percentile-bootstrap confidence interval.

    Treats the values as independent; for crossed trips use
    :func:`cluster_bootstrap_mean_ci`. NaNs are dropped first. Returns ``(mean, lo, hi)``;
    ``(nan, nan, nan)`` for no values, ``(x0, nan, nan)`` for a single value (one trip
    gives a mean but no interval). The resampling uses ``numpy.random.default_rng(seed)``.
    """
    half_alpha = _check_level(level)
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    arr = _clean(x)
    if arr.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(arr.mean())
    if arr.size == 1:
        return mean, math.nan, math.nan
    means = _bootstrap_means(arr, n_boot, np.random.default_rng(seed))
    lo, hi = np.quantile(means, [half_alpha, 1.0 - half_alpha])
    return mean, float(lo), float(hi)


# ------------------------------------------------------------- two-way cluster bootstrap
def _codes(keys: Sequence[object] | np.ndarray | pd.Series | None, n: int) -> np.ndarray:
    """Integer cluster codes 0..K−1 of ``keys`` (sorted levels; NaN/None is one level).

    ``None`` for the whole argument: every row its own cluster.
    """
    if keys is None:
        return np.arange(n)
    k = pd.Series(np.asarray(keys, dtype=object).ravel())
    if len(k) != n:
        raise ValueError(f"{len(k)} cluster keys for {n} values")
    try:
        return pd.factorize(k, sort=True, use_na_sentinel=False)[0]
    except TypeError:  # mixed key types: order by their text
        return pd.factorize(k.astype(str), sort=True)[0]


def _draw_counts(n_levels: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """(size, n_levels) times each level is drawn in ``n_levels`` draws with replacement.

    One level: always drawn once, without consuming random numbers.
    """
    if n_levels == 1:
        return np.ones((size, 1))
    idx = rng.integers(0, n_levels, size=(size, n_levels))
    flat = (idx + n_levels * np.arange(size)[:, None]).ravel()
    return np.bincount(flat, minlength=size * n_levels).reshape(size, n_levels).astype(float)


def _contract(cells: np.ndarray, weights: Sequence[np.ndarray]) -> np.ndarray:
    """``Σ_{i,j,…} w0[b,i] w1[b,j] … cells[i,j,…]`` for every replicate b (one weight matrix
    (b, L_k) per axis of ``cells``)."""
    t = np.tensordot(weights[0], cells, axes=(1, 0))  # (b, L1, L2, ...)
    for w in weights[1:]:
        t = np.einsum("bj...,bj->b...", t, w)
    return t


def crossed_bootstrap_means(
    x: Sequence[float] | np.ndarray | pd.Series,
    factors: Sequence[Sequence[object] | np.ndarray | pd.Series | None],
    n_boot: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """``n_boot`` cluster bootstrap replicates of the mean over any number of crossed factors.

    The multi-way generalisation of the pigeonhole bootstrap (Owen 2007, §4; McCullagh
    2000): x holds one value per row; ``factors`` one key per row for each crossed factor
    (``None``: every row its own level). NaN values are dropped. Each replicate draws the
    L_k levels of every factor k independently with replacement (counts w_k) and returns
    ``Σ Π_k w_k[i_k] S[i] / Σ Π_k w_k[i_k] N[i]`` over the cells i = (i_0, i_1, …), S and N
    the cells' sums and counts — the mean over the cells of every resampled combination,
    each counted with the product of its levels' multiplicities. The factors are drawn in
    the order given, each chunk of replicates in turn. Vectorised over replicates
    (``tensordot``/``einsum``) in memory-bounded chunks; a replicate whose resampled cells
    hold no row is NaN.
    """
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    if len(factors) < 1:
        raise ValueError("crossed_bootstrap_means needs at least one factor")
    vals = np.asarray(x, dtype=float).ravel()
    codes = [_codes(f, vals.size) for f in factors]
    keep = ~np.isnan(vals)
    vals = vals[keep]
    if vals.size == 0:
        return np.full(n_boot, math.nan)
    codes = [pd.factorize(c[keep], sort=True)[0] for c in codes]
    shape = tuple(int(c.max()) + 1 for c in codes)
    flat = np.ravel_multi_index(codes, shape)
    n_cells = int(np.prod(shape))
    sums = np.bincount(flat, weights=vals, minlength=n_cells).reshape(shape)
    counts = np.bincount(flat, minlength=n_cells).astype(float).reshape(shape)
    out = np.empty(n_boot)
    per_rep = max(max(shape), int(np.prod(shape[1:])) if len(shape) > 1 else 1)
    per_chunk = max(1, _BOOT_CHUNK_VALUES // per_rep)
    for start in range(0, n_boot, per_chunk):
        stop = min(n_boot, start + per_chunk)
        w = [_draw_counts(n, stop - start, rng) for n in shape]
        num = _contract(sums, w)
        den = _contract(counts, w)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[start:stop] = np.where(den > 0, num / np.where(den > 0, den, 1.0), math.nan)
    return out


def cluster_bootstrap_means(
    x: Sequence[float] | np.ndarray | pd.Series,
    settings: Sequence[object] | np.ndarray | pd.Series | None,
    seeds: Sequence[object] | np.ndarray | pd.Series | None,
    n_boot: int,
    rng: np.random.Generator,
    training_seeds: Sequence[object] | np.ndarray | pd.Series | None = None,
) -> np.ndarray:
    """``n_boot`` two-way cluster ("pigeonhole", Owen 2007) bootstrap replicates of the mean,
    or three-way with ``training_seeds``.

    x: one value per trip; settings, seeds: the trip's two crossed cluster keys (``None``:
    every row its own cluster along that way, so ``seeds=None`` with one setting is the
    i.i.d. bootstrap). NaN values are dropped. Each replicate draws the R settings and the
    C seeds independently with replacement (counts w_r, v_c) and returns
    ``Σ w_r v_c S_rc / Σ w_r v_c N_rc``, S and N the cells' sums and counts — the mean over
    the cells of all resampled pairs (:func:`crossed_bootstrap_means`). ``training_seeds``
    (one key per row, a learned controller's training seed): a third crossed factor,
    resampled independently of the other two — the replicate is then the mean over the
    resampled (setting, seed, training seed) cells. A replicate whose resampled cells hold
    no trip (a very sparse table) is NaN.
    """
    factors = [settings, seeds] if training_seeds is None else [settings, seeds,
                                                                 training_seeds]
    return crossed_bootstrap_means(x, factors, n_boot, rng)


def _percentile_ci(boot: np.ndarray, level: float) -> tuple[float, float]:
    half_alpha = _check_level(level)
    b = boot[~np.isnan(boot)]
    if b.size == 0:
        return math.nan, math.nan
    lo, hi = np.quantile(b, [half_alpha, 1.0 - half_alpha])
    return float(lo), float(hi)


def cluster_bootstrap_mean_ci(
    x: Sequence[float] | np.ndarray | pd.Series,
    settings: Sequence[object] | np.ndarray | pd.Series | None,
    seeds: Sequence[object] | np.ndarray | pd.Series | None,
    level: float = DEFAULT_LEVEL,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
    *,
    training_seeds: Sequence[object] | np.ndarray | pd.Series | None = None,
) -> tuple[float, float, float]:
    """Mean of ``x`` with a two-way cluster bootstrap percentile interval (setting × seed),
    three-way (× training seed) with ``training_seeds``.

    See :func:`cluster_bootstrap_means`. Returns ``(mean, lo, hi)``; ``(nan, nan, nan)``
    without values, ``(x0, nan, nan)`` for a single value. Resampling uses
    ``numpy.random.default_rng(seed)``.
    """
    _check_level(level)
    vals = np.asarray(x, dtype=float).ravel()
    ok = vals[~np.isnan(vals)]
    if ok.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(ok.mean())
    if ok.size == 1:
        return mean, math.nan, math.nan
    boot = cluster_bootstrap_means(vals, settings, seeds, n_boot, np.random.default_rng(seed),
                                   training_seeds=training_seeds)
    lo, hi = _percentile_ci(boot, level)
    return mean, lo, hi


def bootstrap_p_value(boot: np.ndarray, null: float = 0.0) -> float:
    """Two-sided bootstrap p-value of ``H0: parameter = null`` from replicates ``boot``.

    ``p = min(1, 2 · min(#(d* ≤ null) + 1, #(d* ≥ null) + 1) / (B + 1))`` over the B
    non-NaN replicates (Davison & Hinkley 1997, §4.4): never 0, and 1 when every replicate
    equals ``null`` (a tie). NaN without replicates.
    """
    b = np.asarray(boot, dtype=float)
    b = b[~np.isnan(b)]
    if b.size == 0:
        return math.nan
    below = int(np.count_nonzero(b <= null)) + 1
    above = int(np.count_nonzero(b >= null)) + 1
    return float(min(1.0, 2.0 * min(below, above) / (b.size + 1)))


def bootstrap_one_sided_p(boot: np.ndarray, bound: float, alternative: str) -> float:
    """One-sided bootstrap p-value: ``alternative="greater"`` tests H0 ``θ ≤ bound`` by
    ``(#(d* ≤ bound) + 1)/(B + 1)``; ``"less"`` tests H0 ``θ ≥ bound`` by
    ``(#(d* ≥ bound) + 1)/(B + 1)``."""
    b = np.asarray(boot, dtype=float)
    b = b[~np.isnan(b)]
    if b.size == 0:
        return math.nan
    if alternative == "greater":
        k = np.count_nonzero(b <= bound)
    elif alternative == "less":
        k = np.count_nonzero(b >= bound)
    else:
        raise ValueError(f"alternative must be 'greater' or 'less', got {alternative!r}")
    return float((int(k) + 1) / (b.size + 1))


def bootstrap_p_floor(boot: np.ndarray, sides: int = 2) -> float:
    """The smallest p-value a bootstrap test on the replicates ``boot`` can give: ``sides /
    (B + 1)`` over the B non-NaN replicates (:func:`bootstrap_p_value` with every replicate
    on one side of the null: ``sides = 2``; :func:`bootstrap_one_sided_p`: ``sides = 1``).
    A p at this floor is only an upper bound on the p the data would give with more
    resamples. NaN without replicates."""
    if sides not in (1, 2):
        raise ValueError(f"sides must be 1 or 2, got {sides!r}")
    b = np.asarray(boot, dtype=float)
    n = int(np.count_nonzero(~np.isnan(b)))
    return math.nan if n == 0 else float(min(1.0, sides / (n + 1)))


def at_floor(p: float, floor: float) -> bool:
    """Whether ``p`` is at (or below) the resampling floor ``floor`` (False for NaN)."""
    return not (math.isnan(p) or math.isnan(floor)) and p <= floor * (1 + 1e-9)


#: Replicates beyond the null that a p-value at the strictest Holm threshold α/m rests on
#: when the resamples come from :func:`required_n_boot` (invented; the Monte Carlo relative
#: error of such a p is then about 1/√10 ≈ 30 %).
P_FLOOR_HEADROOM = 10


def required_n_boot(n_tests: int, alpha: float, sides: int = 2,
                    headroom: int = P_FLOOR_HEADROOM) -> int:
    """The fewest bootstrap resamples B for which a family of ``n_tests`` Holm-corrected
    tests at family-wise level ``alpha`` is not limited by the resampling floor.

    Holm's strictest threshold is α/m (m = ``n_tests``); a ``sides``-sided bootstrap p is at
    least ``sides/(B + 1)`` (:func:`bootstrap_p_floor`). B is the smallest integer with
    ``sides/(B + 1) ≤ α/(headroom · m)``: the floor lies a factor ``headroom`` below α/m, so
    the smallest p-values are decided by the data, not by B.
    """
    if isinstance(n_tests, bool) or not isinstance(n_tests, (int, np.integer)) or n_tests < 1:
        raise ValueError(f"n_tests must be an integer >= 1, got {n_tests!r}")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha!r}")
    if sides not in (1, 2):
        raise ValueError(f"sides must be 1 or 2, got {sides!r}")
    if isinstance(headroom, bool) or not isinstance(headroom, (int, np.integer)) or headroom < 1:
        raise ValueError(f"headroom must be an integer >= 1, got {headroom!r}")
    return max(1, math.ceil(sides * headroom * int(n_tests) / alpha - 1e-9) - 1)


def _ceil_sig(x: float, digits: int) -> float:
    """``x`` > 0 rounded *up* to ``digits`` significant digits (a bound stays a bound)."""
    e = math.floor(math.log10(x)) - digits + 1
    return math.ceil(x / 10.0**e - 1e-9) * 10.0**e


def format_p(p: float, floor: float = math.nan, *, bound: bool = False, digits: int = 3
             ) -> str:
    """A p-value as text: ``"0.0123"`` when measured; ``"≤ 0.0002"`` when ``p`` is at the
    resampling ``floor`` (:func:`at_floor`: then it shows the floor, the data say only that
    p is at most that) or ``bound`` is set (a Holm-adjusted p computed from a p at its floor,
    :func:`holm_bounds`); a bound is rounded up. ``"n/a"`` for NaN."""
    if math.isnan(p):
        return "n/a"
    if at_floor(p, floor):
        return f"≤ {_ceil_sig(floor, digits):.{digits}g}"
    if bound and p > 0:
        return f"≤ {_ceil_sig(p, digits):.{digits}g}"
    return f"{p:.{digits}g}"


def mcnemar_exact(a: Sequence[bool] | np.ndarray, b: Sequence[bool] | np.ndarray
                  ) -> tuple[int, int, float]:
    """McNemar's exact test for paired 0/1 outcomes ``a``, ``b`` (same trips, same order).

    Returns ``(n10, n01, p)``: trips where only ``a`` is 1, where only ``b`` is 1, and the
    two-sided exact p-value, ``scipy.stats.binomtest(n10, n10 + n01, 0.5)`` (1 without
    discordant pairs). It takes the pairs as independent.
    """
    xa = np.asarray(a, dtype=bool)
    xb = np.asarray(b, dtype=bool)
    if xa.shape != xb.shape:
        raise ValueError("mcnemar_exact needs paired outcomes of equal length")
    n10 = int(np.count_nonzero(xa & ~xb))
    n01 = int(np.count_nonzero(~xa & xb))
    p = 1.0 if n10 + n01 == 0 else float(binomtest(n10, n10 + n01, 0.5).pvalue)
    return n10, n01, p


def holm(pvalues: Sequence[float] | np.ndarray) -> np.ndarray:
    """Holm's step-down adjusted p-values (Holm 1979), in the input order.

    Sorted ascending p_(1) ≤ … ≤ p_(m): adjusted p_(i) = max_{j ≤ i} min(1, (m − j + 1)
    p_(j)). Reject at family-wise level α exactly those with adjusted p ≤ α. NaNs stay NaN
    and do not count towards m.
    """
    p = np.asarray(pvalues, dtype=float)
    out = np.full(p.shape, math.nan)
    ok = np.flatnonzero(~np.isnan(p))
    m = ok.size
    if m == 0:
        return out
    order = ok[np.argsort(p[ok], kind="stable")]
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    out[order] = np.maximum.accumulate(scaled)
    return out


def holm_bounds(pvalues: Sequence[float] | np.ndarray,
                censored: Sequence[bool] | np.ndarray) -> np.ndarray:
    """Which of :func:`holm`'s adjusted p-values are only upper bounds.

    ``censored[i]``: ``pvalues[i]`` is at its resampling floor (:func:`at_floor`), so the
    true p is at most that value. An adjusted p_(i) = max_{j ≤ i} min(1, (m − j + 1) p_(j))
    is then a bound exactly when no uncensored term reaches the maximum (a censored term
    can only be smaller than written; an uncensored one at the maximum pins it). NaN p's
    are False.
    """
    p = np.asarray(pvalues, dtype=float)
    cen = np.asarray(censored, dtype=bool)
    if cen.shape != p.shape:
        raise ValueError(f"censored has shape {cen.shape}, pvalues {p.shape}")
    out = np.zeros(p.shape, dtype=bool)
    ok = np.flatnonzero(~np.isnan(p))
    m = ok.size
    if m == 0:
        return out
    order = ok[np.argsort(p[ok], kind="stable")]
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    running = np.maximum.accumulate(scaled)
    measured = np.maximum.accumulate(np.where(cen[order], -np.inf, scaled))
    out[order] = measured < running
    return out


def holm_with_bounds(pvalues: Sequence[float] | np.ndarray,
                     floors: Sequence[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Holm-adjusted p-values of a family (:func:`holm`) and which of them are only upper
    bounds (:func:`holm_bounds`), where ``floors[i]`` is the resampling floor of
    ``pvalues[i]`` (:func:`bootstrap_p_floor`; a p at it is censored, :func:`at_floor`)."""
    p = np.asarray(pvalues, dtype=float)
    f = np.asarray(floors, dtype=float)
    if p.shape != f.shape:
        raise ValueError(f"pvalues {p.shape} and floors {f.shape} differ in shape")
    if p.size == 0:
        return np.array([], dtype=float), np.array([], dtype=bool)
    censored = np.array([at_floor(x, y) for x, y in zip(p, f, strict=True)], dtype=bool)
    return holm(p), holm_bounds(p, censored)


def _natural_key(name: str) -> list[tuple[int, int | str]]:
    """Sort key that orders embedded integers numerically ("fixed2" < "fixed10")."""
    return [(0, int(t)) if t.isdigit() else (1, t.lower()) for t in re.split(r"(\d+)", name) if t]


def sorted_controllers(names: Iterable[str]) -> list[str]:
    """Unique controller names in the stable order used by every summary and figure."""
    return sorted({str(n) for n in names}, key=_natural_key)


def _require(results: pd.DataFrame, cols: Sequence[str]) -> None:
    missing = [c for c in cols if c not in results.columns]
    if missing:
        raise ValueError(f"results table lacks column(s) {missing}")


def _cluster_keys(g: pd.DataFrame, keys: Sequence[str]
                  ) -> tuple[object, object, object, str]:
    """The crossed cluster keys of ``g``: (setting, seed, training seed or ``None``, method).

    The training seed is a third factor when ``g`` has a ``training_seed`` column with more
    than one value (:func:`analysis.labels.pool_training_seeds`); without the trip keys,
    ``None``, zeros and the i.i.d. method.
    """
    if len(keys) == 2 and all(k in g.columns for k in keys):
        if training_seeds(g) > 1:
            return (g[keys[0]].to_numpy(), g[keys[1]].to_numpy(),
                    g[TRAINING_SEED].to_numpy(), THREE_WAY_METHOD)
        return g[keys[0]].to_numpy(), g[keys[1]].to_numpy(), None, CLUSTER_METHOD
    return None, np.zeros(len(g)), None, IID_METHOD


def _sorted_rows(g: pd.DataFrame, keys: Sequence[str]) -> pd.DataFrame:
    """``g`` in a canonical order (trip keys, then training seed), so that every sum, and
    with it every bootstrap replicate, is independent of the table's row order."""
    cols = [k for k in (*keys, TRAINING_SEED) if k in g.columns]
    return g.sort_values(cols, kind="stable") if cols else g


def summary_layout() -> tuple[tuple[metrics.Metric, ...], tuple[metrics.Metric, ...]]:
    """(the metrics summarised before the comfort-class counts, those after), from
    :data:`analysis.metrics.METRICS`: the headline metrics, then the other ``ci`` and
    ``rate`` ones; after the counts the ``mean`` and ``max`` ones (each group in table
    order)."""
    rows = [m for m in metrics.METRICS if m.summary is not None]
    before = [m for m in rows if m.headline]
    before += [m for m in rows if not m.headline and m.summary in ("ci", "rate")]
    after = [m for m in rows if not m.headline and m.summary in ("mean", "max")]
    return tuple(before), tuple(after)


def controller_summary(
    results: pd.DataFrame,
    level: float = DEFAULT_LEVEL,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
    keys: Sequence[str] = TRIP_KEYS,
) -> pd.DataFrame:
    """One row per controller (stable order, :func:`sorted_controllers`).

    results: one row per trip with ``controller``, the metrics the table
    :data:`analysis.metrics.METRICS` marks ``required`` (``late_rate``, ``woke``,
    ``rel_max_movement``), the trip ``keys`` (setting, seed; without them trips are taken
    as independent) and optionally ``class`` and the other summarised metrics (missing
    ones give NaN).

    A controller whose rows carry a ``training_seed`` column with more than one value (an
    agent pooled over its training seeds, :func:`analysis.labels.pool_training_seeds`) is
    summarised over all its rows, and its intervals come from the three-factor bootstrap
    (setting × trip seed × training seed, :data:`THREE_WAY_METHOD`): its result varies with
    the training seed as well as with the trips. Per-seed values: :func:`per_seed_summary`.

    Columns: ``controller``, ``n_trips`` (rows: trips × training seeds for a pooled agent),
    ``n_training_seeds`` (1 unless pooled), ``ci_method`` (how the ``_lo/_hi`` intervals of
    the means were made: :data:`CLUSTER_METHOD`, :data:`THREE_WAY_METHOD` or
    :data:`IID_METHOD`); then each
    summarised metric of the table in :func:`summary_layout`'s order, as its ``summary``
    says (:class:`analysis.metrics.Metric`) — today ``late_rate_mean/_lo/_hi``; ``n_woke``,
    ``wake_rate``, ``wake_rate_lo/_hi`` (the union of the cluster-bootstrap interval
    ``wake_rate_cluster_lo/_hi`` and the exact Clopper–Pearson one ``wake_rate_cp_lo/_hi``,
    so it neither ignores the clustering nor collapses to a point at 0/n or n/n);
    ``late_rate_route_mean/_lo/_hi`` (whole route), ``rel_max_movement_mean/_lo/_hi``,
    ``accumulated_reward_mean/_lo/_hi`` (paper return), ``rms_jerk_mps3_mean/_lo/_hi``,
    ``iso_awv_mps2_mean/_lo/_hi``; ``n_good``, ``n_acceptable``, ``n_poor`` (paper Fig. 4
    classes); ``decision_time_ms_mean`` (mean over trips of the per-trip mean) and
    ``decision_time_ms_max`` (max over trips), in ms.
    Every bootstrap uses ``numpy.random.default_rng(seed)`` afresh.
    """
    required = tuple(m.name for m in metrics.METRICS if m.required)
    _require(results, ("controller", *required))
    before, after = summary_layout()
    rows = []
    for name in sorted_controllers(results["controller"]):
        g = _sorted_rows(results[results["controller"].astype(str) == name], keys)
        ks, kd, kt, method = _cluster_keys(g, keys)
        row: dict[str, object] = {"controller": name, "n_trips": len(g),
                                  "n_training_seeds": training_seeds(g), "ci_method": method}

        def ci(values: object, ks: object = ks, kd: object = kd, kt: object = kt
               ) -> tuple[float, float, float]:
            return cluster_bootstrap_mean_ci(values, ks, kd, level, n_boot, seed,
                                             training_seeds=kt)

        for m in before:
            if m.summary == "rate":
                row |= _rate_columns(m, g, ci, level)
                continue
            values = g[m.name].astype(float) if m.name in g.columns else np.full(len(g), np.nan)
            mean, lo, hi = ci(values)
            row |= {f"{m.name}_mean": mean, f"{m.name}_lo": lo, f"{m.name}_hi": hi}
        counts = class_column(g).value_counts()
        row |= {f"n_{c}": int(counts.get(c, 0)) for c in CLASSES}
        for m in after:
            vals = _clean(g[m.name]) if m.name in g.columns else np.array([])
            row[m.name] = float(getattr(np, m.summary)(vals)) if vals.size else math.nan
        rows.append(row)
    return pd.DataFrame(rows)


def per_seed_summary(
    results: pd.DataFrame,
    level: float = DEFAULT_LEVEL,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
    keys: Sequence[str] = TRIP_KEYS,
) -> pd.DataFrame:
    """:func:`controller_summary` with every training seed of a pooled agent its own row.

    ``results`` may be pooled (a ``training_seed`` column,
    :func:`analysis.labels.pool_training_seeds`) or not (seed rows labelled
    ``<label>.seed<k>``). Each row is one (agent, training seed): its intervals are the
    two-way (setting × seed) ones of that seed's trips. Columns: ``controller`` (the seed's
    row label, :func:`analysis.labels.seed_label`), ``agent`` (the pooled label),
    ``training_seed``, then :func:`controller_summary`'s columns after ``controller``.
    """
    pooled = pool_training_seeds(results)
    split = pooled.assign(controller=[seed_label(str(c), int(t)) for c, t in
                                      zip(pooled["controller"], pooled[TRAINING_SEED],
                                          strict=True)]).drop(columns=TRAINING_SEED)
    s = controller_summary(split, level=level, n_boot=n_boot, seed=seed, keys=keys)
    parsed = [seed_of_label(str(c)) for c in s["controller"]]
    s.insert(1, "agent", [a for a, _ in parsed])
    s.insert(2, TRAINING_SEED, [int(t) for _, t in parsed])
    return s


def _union_bound(pick: Callable[..., float], a: float, b: float) -> float:
    """The bound of the union of two intervals (``pick`` is min for the lower, max for the
    upper), ignoring a NaN one; NaN when both are (a results table without the metric)."""
    finite = [float(x) for x in (a, b) if not math.isnan(x)]
    return pick(finite) if finite else math.nan


def _rate_columns(m: metrics.Metric, g: pd.DataFrame, ci: object, level: float
                  ) -> dict[str, object]:
    """A 0/1 metric's summary: ``n_NAME``, the rate and its intervals (cluster bootstrap,
    Clopper–Pearson, and their union)."""
    rate = m.rate_name or f"{m.name}_rate"
    present = m.name in g.columns
    hits = np.asarray(g[m.name], dtype=bool) if present else np.zeros(len(g), dtype=bool)
    n_hits = int(hits.sum())
    _, c_lo, c_hi = ci(hits.astype(float) if present else np.full(len(g), np.nan))
    if len(g) == 1:
        c_lo = c_hi = math.nan
    cp_lo, cp_hi = clopper_pearson_ci(n_hits, len(g), level) if present else (math.nan,) * 2
    return {f"n_{m.name}": n_hits, rate: n_hits / len(g) if present else math.nan,
            f"{rate}_lo": _union_bound(min, c_lo, cp_lo),
            f"{rate}_hi": _union_bound(max, c_hi, cp_hi),
            f"{rate}_cluster_lo": c_lo, f"{rate}_cluster_hi": c_hi,
            f"{rate}_cp_lo": cp_lo, f"{rate}_cp_hi": cp_hi}


# ------------------------------------------------------------------- paired comparisons
@dataclass(frozen=True, eq=False)
class PairedComparison:
    """``mean(metric | a) − mean(metric | b)`` over the trips both controllers drove.

    ``lo``/``hi``: cluster bootstrap percentile interval of the mean per-trip difference at
    ``level`` (two-way, setting × seed; with a side pooled over training seeds, that side's
    training seeds are a further crossed factor); ``p``: the test's two-sided p-value
    (``p_bootstrap`` from :func:`bootstrap_p_value`; for 0/1 metrics of two unpooled
    controllers also ``p_mcnemar``, and ``p`` is the larger of the two, valid under either
    model); ``p_floor``: the smallest ``p_bootstrap`` the resamples allow
    (:func:`bootstrap_p_floor`; a ``p`` there is only an upper bound, :attr:`p_at_floor`);
    ``training_seeds_a``/``_b``: training seeds pooled on each side (1: not pooled);
    ``boot``: the replicates (not in :meth:`row`).
    """

    metric: str
    a: str
    b: str
    n_pairs: int
    mean_a: float
    mean_b: float
    diff: float
    lo: float
    hi: float
    p: float
    p_bootstrap: float
    p_mcnemar: float
    level: float
    method: str
    boot: np.ndarray
    p_floor: float = math.nan
    training_seeds_a: int = 1
    training_seeds_b: int = 1

    @property
    def p_at_floor(self) -> bool:
        """Whether ``p`` is at the resampling floor (then it is only an upper bound)."""
        return at_floor(self.p, self.p_floor)

    def row(self) -> dict[str, object]:
        """The comparison as a flat dict (without the replicates)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "boot"}


def _is_rate(name: str) -> bool:
    """Whether the table :data:`analysis.metrics.METRICS` summarises ``name`` as a rate (a
    0/1 metric: paired comparisons add McNemar's test)."""
    return any(m.name == name and m.summary == "rate" for m in metrics.METRICS)


def _side(results: pd.DataFrame, name: str, metric: str, keys: Sequence[str]
          ) -> tuple[pd.DataFrame, bool]:
    """One controller's rows for a pairing: ``keys``, its training seed (column
    ``training_seed_<name>``, only when pooled over more than one) and ``metric`` (column
    ``name``); and whether it is pooled."""
    g = results[results["controller"].astype(str) == name]
    if g.empty:
        raise ValueError(f"no trips for controller {name!r}")
    pooled = training_seeds(g) > 1
    idx = [*keys, TRAINING_SEED] if pooled else list(keys)
    if g.duplicated(idx).any():
        raise ValueError(f"controller {name!r} has repeated trip keys {idx}")
    part = g[idx].copy()
    if pooled:
        part = part.rename(columns={TRAINING_SEED: f"{TRAINING_SEED}_{name}"})
    part[name] = g[metric].astype(float).to_numpy()
    return part, pooled


def _paired_values(results: pd.DataFrame, a: str, b: str, metric: str,
                   keys: Sequence[str]) -> tuple[pd.DataFrame, bool, bool]:
    """Per-trip ``metric`` of ``a`` and ``b`` joined on ``keys`` (NaN pairs dropped), in a
    canonical order; and whether each side is pooled over training seeds.

    A pooled side keeps one row per (trip, training seed), so the join holds every
    combination of the two sides' training seeds on each trip (one side pooled: each of its
    seeds paired with the other side's one value of that trip).
    """
    if not keys:
        raise ValueError("a paired comparison needs trip keys to pair on, got keys=()")
    _require(results, ("controller", metric, *keys))
    if a == b:
        raise ValueError("a paired comparison needs two different controllers")
    (pa, pooled_a), (pb, pooled_b) = (_side(results, n, metric, keys) for n in (a, b))
    joined = pa.merge(pb, on=list(keys), how="inner")
    joined = joined.dropna(subset=[a, b])
    order = [c for c in joined.columns if c not in (a, b)]
    if order:
        joined = joined.sort_values(order, kind="stable")
    return joined.reset_index(drop=True), pooled_a, pooled_b


def paired_comparison(
    results: pd.DataFrame,
    a: str,
    b: str,
    metric: str,
    *,
    keys: Sequence[str] = TRIP_KEYS,
    level: float = DEFAULT_LEVEL,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
) -> PairedComparison:
    """Paired difference of ``metric`` between controllers ``a`` and ``b`` on shared trips.

    Trips are matched on ``keys`` (both controllers' trips, NaN pairs dropped). The
    interval and bootstrap p-value come from the two-way cluster bootstrap of the per-trip
    differences (:func:`crossed_bootstrap_means`, clusters ``keys[0]`` × ``keys[1]``;
    seeded by ``seed``). Boolean metrics (``woke``) are 0/1: the difference of rates, with
    McNemar's exact test added (:func:`mcnemar_exact`).

    A side pooled over its training seeds (a ``training_seed`` column with more than one
    value among its rows, :func:`analysis.labels.pool_training_seeds`): each of its
    (trip, training seed) values is paired with the other side's value on that trip (both
    pooled: every combination of the two sides' training seeds), and the bootstrap resamples
    that side's training seeds as a further crossed factor (setting × seed × training seed,
    :data:`THREE_WAY_METHOD`), so the interval carries the training-seed variance. McNemar's
    test is then left out (NaN): the pairs of one trip are not independent. ``n_pairs``
    counts shared trips.
    """
    _check_level(level)
    j, pooled_a, pooled_b = _paired_values(results, a, b, metric, keys)
    xa, xb = j[a].to_numpy(), j[b].to_numpy()
    d = xa - xb
    n = int(len(j[list(keys)].drop_duplicates()))
    binary = _is_rate(metric) or results[metric].dtype == bool
    pooled = pooled_a or pooled_b
    if d.size >= 2:
        factors: list[object] = [j[keys[0]].to_numpy(),
                                 j[keys[1]].to_numpy() if len(keys) > 1 else np.zeros(d.size)]
        factors += [j[f"{TRAINING_SEED}_{name}"].to_numpy()
                    for name, on in ((a, pooled_a), (b, pooled_b)) if on]
        boot = crossed_bootstrap_means(d, factors, n_boot, np.random.default_rng(seed))
        lo, hi = _percentile_ci(boot, level)
        p_boot = bootstrap_p_value(boot)
    else:
        boot, lo, hi, p_boot = np.array([]), math.nan, math.nan, math.nan
    use_mcnemar = binary and not pooled
    p_mc = mcnemar_exact(xa > 0.5, xb > 0.5)[2] if use_mcnemar else math.nan
    p = math.nan if math.isnan(p_boot) and math.isnan(p_mc) else float(np.nanmax([p_boot, p_mc]))
    if pooled:
        who = " and ".join(name for name, on in ((a, pooled_a), (b, pooled_b)) if on)
        method = ("paired cluster bootstrap of per-trip differences (setting x seed x "
                  f"training seed of {who})")
        if binary:
            method += "; no McNemar test (pooled training seeds: pairs not independent)"
    else:
        method = "paired two-way cluster bootstrap of per-trip differences"
        if binary:
            method += "; McNemar exact test (p = max of both)"
    n_ts = {name: int(j[f"{TRAINING_SEED}_{name}"].nunique()) if on and len(j) else 1
            for name, on in ((a, pooled_a), (b, pooled_b))}
    return PairedComparison(
        metric=metric, a=a, b=b, n_pairs=n,
        mean_a=float(xa.mean()) if d.size else math.nan,
        mean_b=float(xb.mean()) if d.size else math.nan,
        diff=float(d.mean()) if d.size else math.nan, lo=lo, hi=hi, p=p, p_bootstrap=p_boot,
        p_mcnemar=p_mc, level=level, method=method, boot=boot,
        p_floor=bootstrap_p_floor(boot) if boot.size else math.nan,
        training_seeds_a=n_ts[a], training_seeds_b=n_ts[b],
    )


def compare(
    results: pd.DataFrame,
    a: str,
    b: str,
    metric: str,
    *,
    keys: Sequence[str] = TRIP_KEYS,
    level: float = DEFAULT_LEVEL,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
) -> dict[str, object]:
    """Difference ``mean(metric | a) − mean(metric | b)`` with a bootstrap interval.

    Paired when both controllers have exactly the same set of trip ``keys`` (each key
    once per controller and training seed): :func:`paired_comparison` (cluster bootstrap of
    the per-trip differences, with a pooled side's training seeds as a further factor).
    Otherwise unpaired: each group is resampled independently (i.i.d.) and the difference
    of the resampled means taken.
    Boolean metrics (``woke``) compare as proportions.

    Returns ``metric, a, b, paired, n_a, n_b, mean_a, mean_b, diff, lo, hi, level,
    method`` (and ``p`` when paired); for a paired comparison ``n_a == n_b`` = pairs used.
    """
    half_alpha = _check_level(level)
    if a == b:
        raise ValueError("compare needs two different controllers")
    _require(results, ("controller", metric))
    ga = results[results["controller"].astype(str) == a]
    gb = results[results["controller"].astype(str) == b]
    for name, g in ((a, ga), (b, gb)):
        if g.empty:
            raise ValueError(f"no trips for controller {name!r}")

    paired = False
    if keys and all(k in results.columns for k in keys):
        def trips(g: pd.DataFrame) -> tuple[bool, set[object]]:
            own = [*keys, TRAINING_SEED] if training_seeds(g) > 1 else list(keys)
            return (not g.duplicated(own).any(),
                    set(pd.MultiIndex.from_frame(g[list(keys)]).unique()))

        (ua, ta), (ub, tb) = trips(ga), trips(gb)
        paired = ua and ub and ta == tb

    if paired:
        pc = paired_comparison(results, a, b, metric, keys=keys, level=level, n_boot=n_boot,
                               seed=seed)
        return {"metric": metric, "a": a, "b": b, "paired": True, "n_a": pc.n_pairs,
                "n_b": pc.n_pairs, "mean_a": pc.mean_a, "mean_b": pc.mean_b,
                "diff": pc.diff, "lo": pc.lo, "hi": pc.hi, "level": level,
                "method": pc.method, "p": pc.p}
    rng = np.random.default_rng(seed)
    xa = _clean(np.asarray(ga[metric], dtype=float))
    xb = _clean(np.asarray(gb[metric], dtype=float))
    diff = float(xa.mean() - xb.mean()) if xa.size and xb.size else math.nan
    if xa.size >= 2 and xb.size >= 2:
        boot = _bootstrap_means(xa, n_boot, rng) - _bootstrap_means(xb, n_boot, rng)
        lo, hi = np.quantile(boot, [half_alpha, 1 - half_alpha])
    else:
        lo = hi = math.nan
    return {
        "metric": metric,
        "a": a,
        "b": b,
        "paired": False,
        "n_a": int(xa.size),
        "n_b": int(xb.size),
        "mean_a": float(xa.mean()) if xa.size else math.nan,
        "mean_b": float(xb.mean()) if xb.size else math.nan,
        "diff": diff,
        "lo": float(lo),
        "hi": float(hi),
        "level": level,
        "method": "unpaired percentile bootstrap of the difference of means (trips i.i.d.)",
    }
