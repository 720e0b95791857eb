"""The results tables of a bundle, as DataFrames and Markdown (``sleepcruise report``).

Every table is a function of a bundle's per-trip table only (:mod:`toolkit.report.bundle`),
so the README's tables are what this module prints for the shipped bundles (a test checks
it). An agent trained with several seeds (rows ``LSTM``, ``LSTM.seed1``, …,
:mod:`analysis.labels`) is one pooled row whose intervals resample training seeds as a
third factor (:func:`analysis.stats.controller_summary`); its seeds' own values are in
:func:`per_seed_table`.

Objectives (:data:`OBJECTIVES`): ``paper`` scores a trip by the paper's episode return
(``accumulated_reward``), ``whole_route`` by the whole-route objective
(:func:`analysis.metrics.whole_route_return`); each has its own bound row
(:data:`BOUND_LABELS`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from analysis.labels import pool_training_seeds
from analysis.metrics import whole_route_return
from analysis.regret import regret_table
from analysis.stats import (
    DEFAULT_N_BOOT,
    bootstrap_p_floor,
    controller_summary,
    format_p,
    holm_with_bounds,
    paired_comparison,
    required_n_boot,
)
from envs.gym.reward import DEFAULT_WAKE_PENALTY

#: objective → (its return column in a trip table, its name in the tables)
OBJECTIVES: dict[str, tuple[str, str]] = {
    "paper": ("accumulated_reward", "episode return (paper)"),
    "whole_route": ("whole_route_return", "whole-route return"),
}
#: The bound's row label under each objective (``oracle:objective=…``; ``late``: the least
#: late sequence that never wakes the infant, a bound on lateness, not on a return).
BOUND_LABELS: dict[str, str] = {
    "paper": "Bound-clairvoyant",
    "whole_route": "Bound-whole_route",
    "late": "Bound-late",
}
#: The λ values of the penalty sensitivity (reward units per wake-up).
PENALTIES: tuple[float, ...] = (0.5, 1.0, DEFAULT_WAKE_PENALTY, 3.0, 5.0)
#: Family-wise α of the verdict lines (Holm over each objective's tests).
ALPHA = 0.05


def with_objectives(trips: pd.DataFrame,
                    wake_penalty: float = DEFAULT_WAKE_PENALTY) -> pd.DataFrame:
    """``trips`` with the ``whole_route_return`` column at λ = ``wake_penalty`` (recomputed
    from the route's rewards and wake-ups, so any λ can be asked of one run)."""
    return trips.assign(whole_route_return=whole_route_return(trips, wake_penalty))


def _fmt(x: float, digits: int = 2) -> str:
    return "—" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def _ci(mean: float, lo: float, hi: float, digits: int = 2) -> str:
    if not np.isfinite(mean):
        return "—"
    return f"{_fmt(mean, digits)} [{_fmt(lo, digits)}, {_fmt(hi, digits)}]"


def ci_text(mean: float, lo: float, hi: float, digits: int = 2) -> str:
    """``mean [lo, hi]`` to ``digits`` decimals (``—`` for NaN)."""
    return _ci(float(mean), float(lo), float(hi), digits)


def markdown(df: pd.DataFrame) -> str:
    """A DataFrame of strings as a GitHub Markdown table (``|`` in cells escaped)."""
    def cell(v: object) -> str:
        return str(v).replace("|", "\\|")

    head = "| " + " | ".join(map(cell, df.columns)) + " |"
    rule = "| " + " | ".join("---" for _ in df.columns) + " |"
    body = ["| " + " | ".join(cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join([head, rule, *body])


def _code(label: str) -> str:
    return f"`{label}`"


def _is_bound(label: str) -> bool:
    return label in BOUND_LABELS.values()


def controllers_of(trips: pd.DataFrame) -> list[str]:
    """The pooled table's controllers in the bundle's order (bounds last)."""
    names = list(dict.fromkeys(pool_training_seeds(trips)["controller"]))
    return [n for n in names if not _is_bound(n)] + [n for n in names if _is_bound(n)]


def main_table(trips: pd.DataFrame, objective: str = "paper", *,
               n_boot: int = DEFAULT_N_BOOT) -> pd.DataFrame:
    """The main comparison: one row per controller (agents pooled over their training
    seeds), the bound of ``objective`` last; late rates, wake-up rate, movement, the
    objective's return and the regret against that bound, with 95 % intervals."""
    ret_col, ret_name = OBJECTIVES[objective]
    bound = BOUND_LABELS[objective]
    other_bounds = [b for b in BOUND_LABELS.values() if b != bound]
    pooled = pool_training_seeds(with_objectives(trips))
    pooled = pooled[~pooled["controller"].isin(other_bounds)]
    summary = controller_summary(pooled, n_boot=n_boot).set_index("controller")
    have_bound = bound in set(pooled["controller"])
    regret = (regret_table(pooled, bound, [c for c in controllers_of(pooled) if c != bound],
                           n_boot=n_boot, reward_metric=ret_col).set_index("controller")
              if have_bound else None)
    rows = []
    for name in controllers_of(pooled):
        s = summary.loc[name]
        seeds = pooled.loc[pooled["controller"] == name, "training_seed"].nunique()
        row = {
            "controller": _code(name),
            "seeds": str(seeds) if seeds > 1 else "—",
            "trips": str(int(s["n_trips"] / max(seeds, 1))),
            "late rate, paper [95 % CI]": _ci(s.late_rate_mean, s.late_rate_lo, s.late_rate_hi),
            "late rate, whole route [95 % CI]": _ci(s.late_rate_route_mean,
                                                    s.late_rate_route_lo, s.late_rate_route_hi),
            "wake-up rate [95 % CI]": _ci(s.wake_rate, s.wake_rate_lo, s.wake_rate_hi),
            f"{ret_name} [95 % CI]": _ci(s[f"{ret_col}_mean"], s[f"{ret_col}_lo"],
                                         s[f"{ret_col}_hi"]),
        }
        if regret is not None:
            if name in regret.index:
                r = regret.loc[name]
                row["regret vs bound [95 % CI]"] = _ci(r.reward_regret, r.reward_regret_lo,
                                                       r.reward_regret_hi)
                row["lateness gap vs bound [95 % CI]"] = _ci(r.late_gap, r.late_gap_lo,
                                                             r.late_gap_hi)
            else:
                row["regret vs bound [95 % CI]"] = row["lateness gap vs bound [95 % CI]"] = "—"
        row["rel. max movement"] = _fmt(s.rel_max_movement_mean)
        row["RMS jerk (m/s³)"] = _fmt(s.rms_jerk_mps3_mean)
        rows.append(row)
    return pd.DataFrame(rows)


def per_seed_table(trips: pd.DataFrame) -> pd.DataFrame:
    """Every training seed of every agent trained with more than one: its mean late rate
    (whole route), wake-up rate and both objectives' returns on the bundle's trips."""
    pooled = pool_training_seeds(with_objectives(trips))
    multi = pooled.groupby("controller")["training_seed"].nunique()
    rows = []
    for name in [n for n in controllers_of(pooled) if multi.get(n, 1) > 1]:
        g = pooled[pooled["controller"] == name]
        for seed, gs in g.groupby("training_seed"):
            rows.append({
                "agent": _code(name), "training seed": str(int(seed)),
                "trips": str(len(gs)),
                "late rate, whole route": _fmt(gs["late_rate_route"].mean()),
                "wake-up rate": _fmt(gs["woke"].astype(float).mean()),
                "episode return (paper)": _fmt(gs["accumulated_reward"].mean()),
                "whole-route return": _fmt(gs["whole_route_return"].mean()),
            })
    return pd.DataFrame(rows, columns=["agent", "training seed", "trips",
                                       "late rate, whole route", "wake-up rate",
                                       "episode return (paper)", "whole-route return"])


def bounds_table(trips: pd.DataFrame) -> pd.DataFrame:
    """The bound under each objective present: what its sequences achieve on both
    objectives, the late rate and the wake-ups (a bound maximises its own objective only)."""
    t = with_objectives(trips)
    rows = []
    for objective, label in BOUND_LABELS.items():
        g = t[t["controller"] == label]
        if g.empty:
            continue
        last = g["wake_section"] == g["n_sections"] - 1
        rows.append({
            "bound": _code(label), "objective": objective, "trips": str(len(g)),
            "episode return (paper)": _fmt(g["accumulated_reward"].mean()),
            "whole-route return": _fmt(g["whole_route_return"].mean()),
            "late rate, whole route": _fmt(g["late_rate_route"].mean()),
            "wake-up rate": _fmt(g["woke"].astype(float).mean()),
            "first wake-up in the last section": f"{int((g['woke'].astype(bool) & last).sum())}"
                                                 f" of {len(g)}",
        })
    return pd.DataFrame(rows)


@dataclass(frozen=True)
class Pair:
    """One verdict line: does ``a`` score higher than ``b`` on the objective's return?"""

    a: str
    b: str


def _best(names: Sequence[str], summary: pd.Series) -> str | None:
    have = [n for n in names if n in summary.index and np.isfinite(summary[n])]
    return max(have, key=lambda n: summary[n]) if have else None


def verdict_pairs(trips: pd.DataFrame) -> list[Pair]:
    """The pairs the verdict lines test: each learned agent (pooled) against each MPC and
    the tuned constant baseline, as present."""
    names = controllers_of(trips)
    agents = [n for n in names if n.split("-")[0] in ("LSTM", "TF", "MLP")]
    others = [n for n in names if n.startswith(("mpc-", "BestFixed"))]
    return [Pair(a, b) for a in agents for b in others]


def verdict_table(trips: pd.DataFrame, objectives: Sequence[str] = ("paper", "whole_route"), *,
                  n_boot: int = DEFAULT_N_BOOT) -> pd.DataFrame:
    """Per objective and pair (:func:`verdict_pairs`): the paired difference of the
    objective's return (a − b, 95 % interval; a pooled agent's training seeds resampled),
    Holm over the objective's pairs (at least :func:`analysis.stats.required_n_boot`
    resamples; a Holm p resting on a p at the resampling floor printed "≤ …"), and the
    verdict "a scores higher": holds (Holm p ≤ α, a > b), refuted (Holm p ≤ α, a < b) or
    undecided."""
    pooled = pool_training_seeds(with_objectives(trips))
    rows = []
    for objective in objectives:
        col = OBJECTIVES[objective][0]
        pairs = verdict_pairs(trips)
        # enough resamples that the floor is no limit at Holm's strictest threshold
        b = max(n_boot, required_n_boot(len(pairs), ALPHA)) if pairs else n_boot
        cmps = [(p, paired_comparison(pooled, p.a, p.b, col, n_boot=b)) for p in pairs]
        adjusted, bounds = holm_with_bounds([c.p for _, c in cmps],
                                            [bootstrap_p_floor(c.boot) for _, c in cmps])
        for (p, c), p_holm, bound in zip(cmps, adjusted, bounds, strict=True):
            decided = p_holm <= ALPHA
            verdict = ("holds" if decided and c.diff > 0 else
                       "refuted" if decided and c.diff < 0 else "undecided")
            rows.append({
                "objective": objective, "claim": f"{_code(p.a)} scores higher than {_code(p.b)}",
                "difference a − b [95 % CI]": _ci(c.diff, c.lo, c.hi),
                "Holm p": format_p(p_holm, bound=bool(bound)),
                "verdict": verdict,
            })
    return pd.DataFrame(rows)


def verdict_summary(trips: pd.DataFrame, *, n_boot: int = DEFAULT_N_BOOT) -> pd.DataFrame:
    """:func:`verdict_table` with one row per pair and one column per objective:
    ``difference [95 % CI], Holm p → verdict``."""
    long = verdict_table(trips, n_boot=n_boot)
    if long.empty:
        return long
    rows: dict[str, dict[str, str]] = {}
    for r in long.to_dict(orient="records"):
        rows.setdefault(r["claim"], {"claim": r["claim"]})[OBJECTIVES[r["objective"]][1]] = (
            f"{r['difference a − b [95 % CI]']}, p {r['Holm p']} → {r['verdict']}")
    return pd.DataFrame(list(rows.values()))


def penalty_table(trips: pd.DataFrame, penalties: Sequence[float] = PENALTIES) -> pd.DataFrame:
    """The whole-route objective at each λ of ``penalties``: every controller's mean
    whole-route return (no bound: it was searched at the default λ only) and the best
    controller, so the verdict's dependence on λ shows."""
    rows = []
    for lam in penalties:
        pooled = pool_training_seeds(with_objectives(trips, lam))
        pooled = pooled[~pooled["controller"].map(_is_bound)]
        means = pooled.groupby("controller", sort=False)["whole_route_return"].mean()
        row = {"λ (per wake-up)": _fmt(lam, 1)}
        row |= {_code(n): _fmt(means[n]) for n in controllers_of(pooled)}
        best = _best(list(means.index), means)
        row["best"] = _code(best) if best else "—"
        rows.append(row)
    return pd.DataFrame(rows)


def regret_frame(trips: pd.DataFrame, objective: str = "paper", *,
                 n_boot: int = DEFAULT_N_BOOT) -> pd.DataFrame | None:
    """:func:`analysis.regret.regret_table` of the pooled table against ``objective``'s
    bound (None without that bound), for the regret figure."""
    bound = BOUND_LABELS[objective]
    pooled = pool_training_seeds(with_objectives(trips))
    if bound not in set(pooled["controller"]):
        return None
    names = [c for c in controllers_of(pooled) if not _is_bound(c)]
    return regret_table(pooled, bound, names, n_boot=n_boot,
                        reward_metric=OBJECTIVES[objective][0])


def nan_to_dash(x: float) -> str:
    """``—`` for NaN, else the number to two decimals (for callers' own cells)."""
    return _fmt(float(x))
