"""Convergence of a training curve: running mean, plateau, band entry, convergence iteration.

Used for the paper's Fig. 3 (arXiv 2506.06459, §V-B: "Both models converge within 500
iterations"). The paper does not define convergence, so it is stated here
(docs/evaluation.md): let m(t) be the trailing running mean (window W iterations,
NaN-aware: iterations in which no episode ended are skipped) of the accumulated reward, and
P the mean of m over the last ``tail`` (10 %) of iterations, the *plateau*. The
*convergence iteration* is the first t after which |m(t′) − P| ≤ tol·|P| (tol = 5 %) for
every t′ ≥ t; if the last iteration is outside the band, the run did not converge (None).
The *reach iteration* is the first t with |m(t) − P| ≤ tol·|P| (m may leave the band again).

Pure functions on arrays: no files, no training, no plotting. Iterations are 1-based.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd
from scipy.stats import t as student_t

#: Band half-width as a fraction of |plateau|.
TOLERANCE = 0.05
#: Fraction of the run, at its end, whose running mean defines the plateau.
TAIL = 0.10


def running_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over ``window`` samples, ignoring NaN (NaN where the window has none)."""
    if window < 1:
        raise ValueError(f"window = {window}: must be >= 1")
    x = np.asarray(x, dtype=float)
    ok = np.isfinite(x)
    s = np.cumsum(np.where(ok, x, 0.0))
    c = np.cumsum(ok)
    s_lag = np.r_[np.zeros(window), s[:-window]] if len(x) > window else np.zeros_like(s)
    c_lag = np.r_[np.zeros(window), c[:-window]] if len(x) > window else np.zeros_like(s)
    n = c - c_lag
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (s - s_lag) / np.maximum(n, 1), np.nan)


def plateau(curve: np.ndarray, window: int = 1, tail: float = TAIL) -> float:
    """Plateau P: mean of the running mean over the last ``tail`` of the run (NaN: no data)."""
    b = band(curve, window, TOLERANCE, tail)
    return math.nan if b is None else b[1]


def band(
    curve: np.ndarray, window: int = 1, tol: float = TOLERANCE, tail: float = TAIL
) -> tuple[np.ndarray, float, float] | None:
    """(running mean m, plateau P, band half-width) of a curve; None if it has no data.

    The half-width is ``tol``·|P|; a zero plateau uses ``tol`` × the running mean's range.
    """
    m = running_mean(curve, window)
    if not np.isfinite(m).any():
        return None
    k = max(1, math.ceil(tail * len(m)))
    p = float(np.nanmean(m[-k:]))
    half = tol * abs(p)
    if half == 0.0:
        half = tol * float(np.nanmax(m) - np.nanmin(m))
    return m, p, half


def convergence_iteration(
    curve: np.ndarray, window: int = 1, tol: float = TOLERANCE, tail: float = TAIL
) -> int | None:
    """First iteration (1-based) after which the running mean stays within the :func:`band`
    of the plateau; None if the last iteration is outside it (or the curve has no data)."""
    b = band(curve, window, tol, tail)
    if b is None:
        return None
    m, p, half = b
    idx = np.flatnonzero(~(np.abs(m - p) <= half))  # NaN counts as outside
    if idx.size == 0:
        return 1
    if idx[-1] == len(m) - 1:
        return None
    return int(idx[-1]) + 2


def reach_iteration(
    curve: np.ndarray, window: int = 1, tol: float = TOLERANCE, tail: float = TAIL
) -> int | None:
    """First iteration (1-based) at which the running mean enters the :func:`band` of
    :func:`convergence_iteration` (it may leave it again: noise); None if never."""
    b = band(curve, window, tol, tail)
    if b is None:
        return None
    m, p, half = b
    idx = np.flatnonzero(np.abs(m - p) <= half)
    return int(idx[0]) + 1 if idx.size else None


def reward_curve(rewards: pd.DataFrame, iterations: int) -> np.ndarray:
    """Accumulated episode reward per iteration 1..iterations (NaN: no episode ended).

    rewards: a training log with ``iteration`` and ``ep_reward_mean`` columns (one row per
    iteration, as a PPO run's ``rewards.csv``).
    """
    s = rewards.set_index("iteration")["ep_reward_mean"].astype(float)
    return s.reindex(range(1, iterations + 1)).to_numpy()


def mean_band(
    curves: np.ndarray, level: float = 0.95
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds (rows) and a two-sided Student-t interval of the mean, per iteration.

    Returns ``(mean, lo, hi)``; NaN bounds where fewer than two seeds have a value.
    """
    curves = np.asarray(curves, dtype=float)
    n = np.sum(np.isfinite(curves), axis=0)
    mean = np.nanmean(curves, axis=0) if curves.size else np.array([])
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # < 2 seeds somewhere: NaN, as meant
        sd = np.nanstd(curves, axis=0, ddof=1)
        half = np.where(
            n >= 2,
            student_t.ppf(0.5 + level / 2, np.maximum(n - 1, 1)) * sd / np.sqrt(np.maximum(n, 1)),
            np.nan,
        )
    return mean, mean - half, mean + half


def definition(window: int, tol: float = TOLERANCE, tail: float = TAIL) -> str:
    """The convergence definition in words, as written next to the results."""
    return (
        f"first iteration after which the trailing running mean (window "
        f"{window}) stays within {tol:.0%} of its plateau (mean over the "
        f"last {tail:.0%} of iterations); None = not converged"
    )


def convergence_summary(
    curves: Mapping[str, np.ndarray],
    window: int,
    claim_iterations: int | None = None,
    tol: float = TOLERANCE,
    tail: float = TAIL,
) -> dict[str, dict[str, Any]]:
    """Per policy (rows of ``curves[policy]`` are seeds, columns iterations 1..n):

    ``convergence_iteration_mean_curve`` / ``_per_seed``, ``reach_iteration_mean_curve`` /
    ``_per_seed``, ``plateau_reward`` (of the mean-over-seeds curve), ``initial_reward``
    (mean over the first ``window`` iterations of all seeds) and, with ``claim_iterations``,
    ``within_paper_claim`` (converged no later than that).
    """
    out: dict[str, dict[str, Any]] = {}
    for policy, c in curves.items():
        c = np.atleast_2d(np.asarray(c, dtype=float))
        mean_curve = np.nanmean(c, axis=0)
        conv = convergence_iteration(mean_curve, window, tol, tail)
        sm = running_mean(mean_curve, window)
        k = max(1, math.ceil(tail * c.shape[1]))
        row: dict[str, Any] = {
            "convergence_iteration_mean_curve": conv,
            "convergence_iteration_per_seed": [
                convergence_iteration(r, window, tol, tail) for r in c
            ],
            "reach_iteration_mean_curve": reach_iteration(mean_curve, window, tol, tail),
            "reach_iteration_per_seed": [reach_iteration(r, window, tol, tail) for r in c],
            "plateau_reward": float(np.nanmean(sm[-k:])),
            "initial_reward": float(np.nanmean(c[:, :window])),
        }
        if claim_iterations is not None:
            row["within_paper_claim"] = conv is not None and conv <= claim_iterations
        out[policy] = row
    return out


def default_window(iterations: int) -> int:
    """Running-mean window for a run of ``iterations``: max(5, iterations / 20)."""
    return max(5, iterations // 20)


__all__: Sequence[str] = (
    "TOLERANCE", "TAIL", "running_mean", "plateau", "band", "convergence_iteration",
    "reach_iteration", "reward_curve", "mean_band", "definition", "convergence_summary",
    "default_window",
)
