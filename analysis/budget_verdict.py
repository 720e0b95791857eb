"""The equal-budget verdict table (``sleepcruise repro budget``): one row per controller,
then one line per pair "RL vs MPC at equal budget".

Rows (:func:`row_table`) pool every learned controller's training seeds
(:func:`analysis.labels.pool_training_seeds`), so their intervals come from the three-factor
bootstrap (setting × trip seed × training seed, :func:`analysis.stats.controller_summary`).

Each pair (:func:`verdict_pairs`: every RL row against every tuned MPC) is tested on the
trips both drove, three paired tests (:data:`PAIR_TESTS`): the episode return (the paper's
objective, the one every family was tuned for), the whole-route late rate and the wake-up
rate (:func:`analysis.stats.paired_comparison`, training seeds a further crossed factor).
Holm's correction runs over all the pairs' tests together (:func:`analysis.stats.
holm_with_bounds`), with B resamples enough for that family (:func:`analysis.stats.
required_n_boot`). The verdict of "RL beats MPC at equal budget" is the return's: *holds*
when the RL row's return is higher at Holm-adjusted p ≤ α, *refuted* when it is lower at
p ≤ α, *undecided* otherwise; the late and wake-up tests say what the difference is made
of (each ``better``, ``worse`` or ``tie`` for the RL row at the same α).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import pandas as pd

from analysis.claims import ALPHA
from analysis.labels import pool_training_seeds, training_seeds
from analysis.stats import (
    DEFAULT_N_BOOT,
    controller_summary,
    format_p,
    holm_with_bounds,
    paired_comparison,
    required_n_boot,
)

#: The tests of one pair: (metric, what RL is expected to do, short name). The return decides
#: the verdict; late and wake-up rates say what the difference is made of.
PAIR_TESTS: tuple[tuple[str, str, str], ...] = (
    ("accumulated_reward", ">", "return"),
    ("late_rate_route", "<", "late (route)"),
    ("woke", "<", "wake-up"),
)
#: The metric that decides a pair's verdict (the paper's objective).
DECIDING_METRIC = "accumulated_reward"
VERDICTS = ("holds", "refuted", "undecided")


def verdict_pairs(rl: Sequence[str], mpc: Sequence[str]) -> list[tuple[str, str]]:
    """Every (RL row, MPC row) pair, RL rows outer, in the given orders."""
    return [(a, b) for a in rl for b in mpc]


def _outcome(expect: str, diff: float, p_holm: float, alpha: float) -> str:
    """``better`` / ``worse`` for the RL side when the Holm-adjusted p ≤ ``alpha``, else
    ``tie``."""
    if math.isnan(diff) or not p_holm <= alpha or diff == 0:
        return "tie"
    return "better" if (diff > 0) == (expect == ">") else "worse"


def pair_tests(results: pd.DataFrame, pairs: Sequence[tuple[str, str]], *,
               alpha: float = ALPHA, n_boot: int | None = None, seed: int = 0) -> pd.DataFrame:
    """One row per (pair, test of :data:`PAIR_TESTS`): ``a`` (RL), ``b`` (MPC), ``metric``,
    ``expect``, ``n_pairs``, ``training_seeds_a/_b``, ``mean_a``, ``mean_b``, ``diff``
    (a − b), ``lo``/``hi`` (95 % interval, not adjusted), ``p``, ``p_floor``, ``p_holm``,
    ``p_holm_bound`` (only an upper bound), ``outcome`` (for the RL side), ``verdict`` (the
    pair's, from the return's row) and ``n_boot``. Holm runs over every row."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha = {alpha!r}: allowed 0 < alpha < 1")
    pooled = pool_training_seeds(results)
    m = len(pairs) * len(PAIR_TESTS)
    boot_n = max(DEFAULT_N_BOOT if n_boot is None else int(n_boot),
                 required_n_boot(m, alpha) if m else 1)
    rows = []
    for a, b in pairs:
        for metric, expect, _ in PAIR_TESTS:
            pc = paired_comparison(pooled, a, b, metric, n_boot=boot_n, seed=seed)
            rows.append({"a": a, "b": b, "metric": metric, "expect": expect,
                         "n_pairs": pc.n_pairs, "training_seeds_a": pc.training_seeds_a,
                         "training_seeds_b": pc.training_seeds_b, "mean_a": pc.mean_a,
                         "mean_b": pc.mean_b, "diff": pc.diff, "lo": pc.lo, "hi": pc.hi,
                         "p": pc.p, "p_floor": pc.p_floor})
    cols = ["a", "b", "metric", "expect", "n_pairs", "training_seeds_a", "training_seeds_b",
            "mean_a", "mean_b", "diff", "lo", "hi", "p", "p_floor"]
    df = pd.DataFrame(rows, columns=cols)
    adjusted, bound = holm_with_bounds(df["p"].to_numpy(float), df["p_floor"].to_numpy(float))
    df["p_holm"], df["p_holm_bound"] = adjusted, bound
    df["outcome"] = [_outcome(r.expect, r.diff, r.p_holm, alpha) for r in df.itertuples()]
    deciding = {(r.a, r.b): {"better": "holds", "worse": "refuted"}.get(r.outcome, "undecided")
                for r in df.itertuples() if r.metric == DECIDING_METRIC}
    df["verdict"] = [deciding[(r.a, r.b)] for r in df.itertuples()]
    df["n_boot"] = boot_n
    return df


def row_table(results: pd.DataFrame, roles: Mapping[str, str],
              oracle: str | None = None) -> pd.DataFrame:
    """One row per controller of ``roles`` (label → role, in that order) present in
    ``results``: ``controller``, ``role``, ``n_training_seeds``, ``n_trips`` (trips × seeds),
    the return, whole-route late rate and wake-up rate with their 95 % intervals, and — when
    the bound ``oracle`` is in the table — the reward regret against it with its interval
    (:func:`analysis.regret.regret_table`)."""
    pooled = pool_training_seeds(results)
    have = [c for c in roles if c in set(pooled["controller"].astype(str))]
    summary = controller_summary(pooled[pooled["controller"].astype(str).isin(have)])
    cols = ["controller", "n_training_seeds", "n_trips",
            "accumulated_reward_mean", "accumulated_reward_lo", "accumulated_reward_hi",
            "late_rate_route_mean", "late_rate_route_lo", "late_rate_route_hi",
            "wake_rate", "wake_rate_lo", "wake_rate_hi"]
    table = summary[cols].set_index("controller").loc[have].reset_index()
    table.insert(1, "role", [roles[c] for c in table["controller"]])
    for col in ("reward_regret", "reward_regret_lo", "reward_regret_hi"):
        table[col] = math.nan
    if oracle is not None and oracle in set(pooled["controller"].astype(str)):
        from analysis.regret import regret_table

        others = [c for c in have if c != oracle]
        if others:
            reg = regret_table(pooled, oracle, others).set_index("controller")
            for col in ("reward_regret", "reward_regret_lo", "reward_regret_hi"):
                table.loc[table["controller"].isin(others), col] = [
                    float(reg.loc[c, col]) for c in table["controller"] if c in others]
    return table


def seeds_per_row(results: pd.DataFrame) -> dict[str, int]:
    """Controller (pooled label) → how many training seeds its rows carry."""
    pooled = pool_training_seeds(results)
    return {str(c): training_seeds(g) for c, g in pooled.groupby("controller", sort=False)}


def distinct_trips(n_trips: int, n_training_seeds: int) -> int:
    """The held-out trips a row covers: ``n_trips`` counts trips × seeds (every seed drives
    them all); a table's ``trips`` column shows the trips, as the main table does."""
    return int(n_trips) // max(int(n_training_seeds), 1)


def _ci(mean: float, lo: float, hi: float) -> str:
    if math.isnan(mean):
        return "—"
    return f"{mean:6.3f} [{lo:6.3f}, {hi:6.3f}]"


def format_rows(rows: pd.DataFrame) -> str:
    """The rows as a fixed-width text table (``*``: pooled over training seeds)."""
    head = (f"{'controller':<22} {'role':<26} {'seeds':>5} {'trips':>5}  "
            f"{'return [95% CI]':<25} {'late rate, route [95% CI]':<25} "
            f"{'wake-up rate [95% CI]':<25} regret vs bound [95% CI]")
    lines = [head]
    for r in rows.itertuples():
        star = "*" if r.n_training_seeds > 1 else ""
        ret = _ci(r.accumulated_reward_mean, r.accumulated_reward_lo, r.accumulated_reward_hi)
        lines.append(
            f"{r.controller + star:<22} {r.role:<26} {int(r.n_training_seeds):>5} "
            f"{distinct_trips(r.n_trips, r.n_training_seeds):>5}  {ret:<25} "
            f"{_ci(r.late_rate_route_mean, r.late_rate_route_lo, r.late_rate_route_hi):<25} "
            f"{_ci(r.wake_rate, r.wake_rate_lo, r.wake_rate_hi):<25} "
            f"{_ci(r.reward_regret, r.reward_regret_lo, r.reward_regret_hi)}")
    return "\n".join(lines)


def _p(p: float, floor: float = math.nan, bound: bool = False) -> str:
    text = format_p(p, floor, bound=bound)
    return f" {text}" if text.startswith("≤") else f"={text}"


def format_pairs(tests: pd.DataFrame, alpha: float = ALPHA) -> str:
    """One line per pair: the verdict, then each test's difference (RL − MPC) with its 95 %
    interval, p and Holm-adjusted p, and the outcome for the RL side."""
    if tests.empty:
        return "RL vs MPC at equal budget: no pair (a tuned RL or MPC row is missing)"
    m, b = len(tests), int(tests["n_boot"].iloc[0])
    names = {metric: short for metric, _, short in PAIR_TESTS}
    lines = [f"RL vs MPC at equal budget (paired on the same trips, RL − MPC; Holm over {m} "
             f"tests at alpha = {alpha:g}, B = {b}; the verdict is the return's):"]
    for (a, bb), g in tests.groupby(["a", "b"], sort=False):
        parts = []
        for r in g.itertuples():
            parts.append(f"{names.get(r.metric, r.metric)} {r.diff:+.3f} [{r.lo:+.3f}, "
                         f"{r.hi:+.3f}] p{_p(r.p, r.p_floor)} Holm "
                         f"p{_p(r.p_holm, bound=bool(r.p_holm_bound))} {r.outcome}")
        lines.append(f"  {g['verdict'].iloc[0].upper():<10} {a} vs {bb}: " + "; ".join(parts))
    return "\n".join(lines)

