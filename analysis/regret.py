"""Regret against the clairvoyant bound (controllers/oracle.py): how far each controller is from
the best level sequence found with the future known, on the same trips.

Regret is a paired difference per trip (:func:`analysis.stats.paired_comparison`, two-way
cluster bootstrap over settings × seeds): the reward gap ``R(oracle) − R(controller)`` of the
paper's accumulated reward (≥ 0 up to the bound's search error) and the lateness gap
``late(controller) − late(oracle)`` of the whole-route late rate (the reward bound is not the
least-late sequence, so this gap can be negative).
"""

from __future__ import annotations

from collections.abc import Sequence

import pandas as pd

from analysis.stats import DEFAULT_LEVEL, DEFAULT_N_BOOT, paired_comparison

#: metric → (column label, sign): the regret is sign × (controller − oracle)
REGRET_METRICS: dict[str, tuple[str, float]] = {
    "accumulated_reward": ("reward_regret", -1.0),
    "late_rate_route": ("late_gap", 1.0),
}


def regret_table(
    results: pd.DataFrame,
    oracle: str,
    controllers: Sequence[str] | None = None,
    *,
    level: float = DEFAULT_LEVEL,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
    reward_metric: str = "accumulated_reward",
) -> pd.DataFrame:
    """One row per controller (not the oracle): each regret, its interval and p-value.

    results: the runner's per-trip table (columns controller, setting, seed and the metrics);
    oracle: the oracle's controller label in it; controllers: the rows (default: all others);
    reward_metric: the return the reward regret is of (the objective's: the paper's
    ``accumulated_reward`` or ``whole_route_return``, against the bound of that objective).
    """
    if oracle not in set(results["controller"]):
        raise ValueError(
            f"regret: oracle {oracle!r} is not among the results' controllers "
            f"{sorted(set(results['controller']))}"
        )
    names = controllers or [c for c in results["controller"].unique() if c != oracle]
    rows = []
    for name in names:
        row: dict[str, object] = {"controller": name}
        for metric, (label, sign) in REGRET_METRICS.items():
            metric = reward_metric if label == "reward_regret" else metric
            cmp = paired_comparison(results, name, oracle, metric,
                                    level=level, n_boot=n_boot, seed=seed)
            lo, hi = sorted((sign * cmp.lo, sign * cmp.hi))
            row.update({label: sign * cmp.diff, f"{label}_lo": lo, f"{label}_hi": hi,
                        f"{label}_p": cmp.p, "n_pairs": cmp.n_pairs})
        rows.append(row)
    return pd.DataFrame(rows)


def between_runs(
    base: pd.DataFrame,
    changed: pd.DataFrame,
    metrics: Sequence[str] = ("late_rate_route", "woke"),
    *,
    level: float = DEFAULT_LEVEL,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
) -> pd.DataFrame:
    """Each controller in both runs, ``changed − base`` per metric, paired on the trips both
    drove (the same setting × seed; e.g. a run with wearable faults against one without):
    the mean difference, its two-way cluster bootstrap interval and p-value
    (:func:`analysis.stats.paired_comparison`; McNemar's test too for ``woke``)."""
    common = [c for c in base["controller"].unique() if c in set(changed["controller"])]
    if not common:
        raise ValueError("the two runs share no controller label")
    rows = []
    for name in common:
        a = changed[changed["controller"] == name].assign(controller="changed")
        b = base[base["controller"] == name].assign(controller="base")
        both = pd.concat([a, b], ignore_index=True)
        row: dict[str, object] = {"controller": name}
        for metric in metrics:
            cmp = paired_comparison(both, "changed", "base", metric,
                                    level=level, n_boot=n_boot, seed=seed)
            row.update({f"{metric}_base": cmp.mean_b, f"{metric}_changed": cmp.mean_a,
                        f"{metric}_diff": cmp.diff, f"{metric}_lo": cmp.lo,
                        f"{metric}_hi": cmp.hi, f"{metric}_p": cmp.p})
        row["n_pairs"] = cmp.n_pairs
        rows.append(row)
    return pd.DataFrame(rows)
