"""Statistics over trips: confidence intervals, per-controller summaries, comparisons.

docs/evaluation.md asks for per-controller mean late rate and wake-up rate with 95 %
confidence intervals over trips and seeds. Methods:

* **Wake-up rate** — a binomial proportion (trips that ended in a wake-up out of all
  trips): the exact Clopper–Pearson interval (Clopper & Pearson, Biometrika 26, 1934),
  from beta quantiles. It guarantees coverage >= the nominal level for every true rate
  (it is conservative), and stays meaningful at 0 or n wake-ups out of n, where
  the Wald interval collapses to a point — the paper's rates come from ~10 trips.
* **Means** (late rate, relative movement, jerk, ISO a_v) — percentile bootstrap of the
  mean (Efron & Tibshirani, *An Introduction to the Bootstrap*, 1993, ch. 13) with a
  seeded :class:`numpy.random.Generator`, so a summary is reproducible bit for bit. The
  late rate is bounded below by 0 and skewed, where a normal/t interval would be
  symmetric and can cross 0; the bootstrap makes no such assumption.
* **Differences** between two controllers — trips share (setting, seed) across
  controllers, so when both controllers ran exactly the same keys the difference is
  paired (bootstrap of the per-trip differences, which removes the trip-to-trip
  variation common to both); otherwise it is unpaired (independent bootstrap of each
  group's mean).

Results tables (one row per trip) are expected to carry ``controller``, the metrics
of :func:`analysis.metrics.trip_metrics` and, for pairing, the trip keys ``setting``
and ``seed``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence

import numpy as np
import pandas as pd
from scipy.stats import beta

from analysis.metrics import class_column

#: Cap on the number of resampled values held in memory at once by the bootstrap.
_BOOT_CHUNK_VALUES = 2_000_000

#: Bootstrap defaults.
DEFAULT_LEVEL = 0.95
DEFAULT_N_BOOT = 10_000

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
    """Sample mean of ``x`` with a percentile-bootstrap confidence interval.

    NaNs are dropped first. Returns ``(mean, lo, hi)``; ``(nan, nan, nan)`` for no
    values, ``(x0, nan, nan)`` for a single value (one trip gives a mean but no
    interval — resampling it would give the falsely certain [x0, x0]).
    The resampling uses ``numpy.random.default_rng(seed)``.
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


def controller_summary(
    results: pd.DataFrame,
    level: float = DEFAULT_LEVEL,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
) -> pd.DataFrame:
    """One row per controller (stable order, :func:`sorted_controllers`).

    results: one row per trip with ``controller``, ``late_rate``, ``woke``,
    ``rel_max_movement`` (required) and optionally ``class``, ``rms_jerk_mps3``,
    ``iso_awv_mps2``, ``decision_time_ms_mean``, ``decision_time_ms_max``
    (missing optional metrics give NaN).

    Columns: ``controller``, ``n_trips``; ``late_rate_mean/_lo/_hi`` (bootstrap);
    ``n_woke``, ``wake_rate``, ``wake_rate_lo/_hi`` (Clopper–Pearson);
    ``rel_max_movement_mean/_lo/_hi``, ``rms_jerk_mps3_mean/_lo/_hi``,
    ``iso_awv_mps2_mean/_lo/_hi`` (bootstrap); ``n_good``, ``n_acceptable``,
    ``n_poor`` (paper Fig. 4 classes); ``decision_time_ms_mean`` (mean over trips of
    the per-trip mean) and ``decision_time_ms_max`` (max over trips), in ms.
    """
    _require(results, ("controller", "late_rate", "woke", "rel_max_movement"))
    rows = []
    for name in sorted_controllers(results["controller"]):
        g = results[results["controller"].astype(str) == name]
        row: dict[str, object] = {"controller": name, "n_trips": len(g)}
        m, lo, hi = bootstrap_mean_ci(g["late_rate"], level, n_boot, seed)
        row |= {"late_rate_mean": m, "late_rate_lo": lo, "late_rate_hi": hi}
        n_woke = int(np.asarray(g["woke"], dtype=bool).sum())
        lo, hi = clopper_pearson_ci(n_woke, len(g), level)
        row |= {"n_woke": n_woke, "wake_rate": n_woke / len(g), "wake_rate_lo": lo,
                "wake_rate_hi": hi}
        for metric in ("rel_max_movement", "rms_jerk_mps3", "iso_awv_mps2"):
            values = g[metric] if metric in g.columns else pd.Series([math.nan])
            m, lo, hi = bootstrap_mean_ci(values, level, n_boot, seed)
            row |= {f"{metric}_mean": m, f"{metric}_lo": lo, f"{metric}_hi": hi}
        counts = class_column(g).value_counts()
        row |= {f"n_{c}": int(counts.get(c, 0)) for c in CLASSES}
        for col, how in (("decision_time_ms_mean", "mean"), ("decision_time_ms_max", "max")):
            vals = _clean(g[col]) if col in g.columns else np.array([])
            row[col] = float(getattr(np, how)(vals)) if vals.size else math.nan
        rows.append(row)
    return pd.DataFrame(rows)


def compare(
    results: pd.DataFrame,
    a: str,
    b: str,
    metric: str,
    *,
    keys: Sequence[str] = ("setting", "seed"),
    level: float = DEFAULT_LEVEL,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
) -> dict[str, object]:
    """Difference ``mean(metric | a) − mean(metric | b)`` with a bootstrap interval.

    Paired when both controllers have exactly the same set of trip ``keys`` (each key
    once per controller): the interval is the percentile bootstrap of the per-trip
    differences (pairs with a NaN on either side dropped). Otherwise unpaired: each
    group is resampled independently and the difference of the resampled means taken.
    Boolean metrics (``woke``) compare as proportions.

    Returns ``metric, a, b, paired, n_a, n_b, mean_a, mean_b, diff, lo, hi, level,
    method``; for a paired comparison ``n_a == n_b`` = number of pairs used.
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
    if all(k in results.columns for k in keys):
        ka = pd.MultiIndex.from_frame(ga[list(keys)])
        kb = pd.MultiIndex.from_frame(gb[list(keys)])
        paired = ka.is_unique and kb.is_unique and set(ka) == set(kb)

    rng = np.random.default_rng(seed)
    if paired:
        sa = pd.Series(np.asarray(ga[metric], dtype=float), index=ka)
        sb = pd.Series(np.asarray(gb[metric], dtype=float), index=kb).reindex(ka)
        both = ~(np.isnan(sa.to_numpy()) | np.isnan(sb.to_numpy()))
        xa, xb = sa.to_numpy()[both], sb.to_numpy()[both]
        d = xa - xb
        diff = float(d.mean()) if d.size else math.nan
        if d.size >= 2:
            lo, hi = np.quantile(_bootstrap_means(d, n_boot, rng), [half_alpha, 1 - half_alpha])
        else:
            lo = hi = math.nan
        method = "paired percentile bootstrap of per-trip differences"
    else:
        xa = _clean(np.asarray(ga[metric], dtype=float))
        xb = _clean(np.asarray(gb[metric], dtype=float))
        diff = float(xa.mean() - xb.mean()) if xa.size and xb.size else math.nan
        if xa.size >= 2 and xb.size >= 2:
            boot = _bootstrap_means(xa, n_boot, rng) - _bootstrap_means(xb, n_boot, rng)
            lo, hi = np.quantile(boot, [half_alpha, 1 - half_alpha])
        else:
            lo = hi = math.nan
        method = "unpaired percentile bootstrap of the difference of means"
    return {
        "metric": metric,
        "a": a,
        "b": b,
        "paired": bool(paired),
        "n_a": int(xa.size),
        "n_b": int(xb.size),
        "mean_a": float(xa.mean()) if xa.size else math.nan,
        "mean_b": float(xb.mean()) if xb.size else math.nan,
        "diff": diff,
        "lo": float(lo),
        "hi": float(hi),
        "level": level,
        "method": method,
    }
