"""The paper's baseline claims (§V-B) as paired tests on a results table, printed with CIs.

Each claim is a set of *components*, each a paired comparison of two controllers on the
trips both drove (:func:`analysis.stats.paired_comparison`: the mean per-trip difference
with a two-way cluster (setting × seed) bootstrap interval and two-sided p-value; for
wake-ups also McNemar's exact test). A component expects ``a > b``, ``a < b`` or ``a ≈ b``
(equivalence within :data:`SIMILAR_LATE_MARGIN`, by two one-sided bootstrap tests, TOST;
Schuirmann, J. Pharmacokinet. Biopharm. 15, 1987). Holm's correction
(:func:`analysis.stats.holm`) runs over every p-value of every claim at once, and a
component is *confirmed* when its adjusted p ≤ α and the difference has the expected
sign (or equivalence is shown), *contradicted* when the adjusted p ≤ α the other way (or
a significant difference where equivalence was expected), *open* otherwise. The
directional decision from a two-sided test keeps the family-wise error rate at α.

Verdicts: ``holds`` / ``refuted`` / ``undecided`` (``n/a`` when a controller it needs is
missing). An ``all`` claim holds when every component is confirmed; a ``pareto`` claim
("trades off better": no later, no more wake-ups, better on one) holds when at least one
component is confirmed and none contradicted. Either is refuted when any component is
contradicted, and undecided otherwise — a tie is undecided, never "holds".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from analysis.stats import (
    DEFAULT_N_BOOT,
    TRIP_KEYS,
    bootstrap_one_sided_p,
    controller_summary,
    holm,
    paired_comparison,
)

#: Family-wise significance level of the claims' tests.
ALPHA = 0.05
#: Invented: the largest difference in mean late rate (a ratio, no unit) still "similar".
SIMILAR_LATE_MARGIN = 0.05

VERDICTS = ("holds", "refuted", "undecided", "n/a")


@dataclass(frozen=True)
class Component:
    """One expected relation ``metric(a) <expect> metric(b)``; ``expect`` is ``">"``,
    ``"<"`` or ``"≈"``."""

    metric: str
    a: str
    b: str
    expect: str


@dataclass(frozen=True)
class Claim:
    """A claim: its text, its components and how they combine (``"all"`` or ``"pareto"``)."""

    text: str
    components: tuple[Component, ...]
    rule: str = "all"


def paper_claims(controllers: Sequence[str], agents: dict[str, str]) -> list[Claim]:
    """The paper's §V-B claims for the controllers present (``agents``: policy → label).

    Without all three baselines (``actn:2``, ``actn:8``, ``rand``) the baseline claims are
    one ``n/a`` claim with no components.
    """
    have = set(controllers)
    a2, a8, rd = "actn:2", "actn:8", "rand"
    claims: list[Claim] = []
    if {a2, a8, rd} <= have:
        claims += [
            Claim("Actn8 wakes the infant most",
                  (Component("woke", a8, a2, ">"), Component("woke", a8, rd, ">"))),
            Claim("Actn2 is latest",
                  (Component("late_rate", a2, a8, ">"), Component("late_rate", a2, rd, ">"))),
            Claim("Rand between Actn2 and Actn8 on wake-up rate",
                  (Component("woke", rd, a2, ">"), Component("woke", rd, a8, "<"))),
            Claim("Rand between Actn2 and Actn8 on late rate",
                  (Component("late_rate", rd, a8, ">"), Component("late_rate", rd, a2, "<"))),
        ]
    else:
        claims.append(Claim("baseline claims", ()))
    baselines = [b for b in (a2, a8, rd) if b in have]
    for name in agents.values():
        for b in baselines:
            claims.append(Claim(
                f"{name} trades off better than {b} (Pareto: no later, no more wake-ups, "
                "better on one)",
                (Component("late_rate", name, b, "<"), Component("woke", name, b, "<")),
                rule="pareto"))
    if {"lstm", "transformer"} <= set(agents):
        lstm, tf = agents["lstm"], agents["transformer"]
        claims.append(Claim(
            f"{lstm} wakes the infant less than {tf} at similar lateness",
            (Component("woke", lstm, tf, "<"), Component("late_rate", lstm, tf, "≈"))))
    return claims


def _agents(results: pd.DataFrame) -> dict[str, str]:
    """policy → controller label of the PPO agents in the table (by their spec)."""
    if "spec" not in results:
        return {}
    found = {}
    for label, spec in results[["controller", "spec"]].drop_duplicates().itertuples(index=False):
        for policy in ("lstm", "transformer", "mlp"):
            if str(spec).startswith(f"ppo-{policy}:"):
                found[policy] = label
    return found


def _outcome(c: Component, diff: float, p_holm: float, p_equiv_holm: float,
             alpha: float) -> str:
    if c.expect == "≈":
        if p_equiv_holm <= alpha:
            return "confirmed"
        return "contradicted" if p_holm <= alpha else "open"
    if not p_holm <= alpha or diff == 0 or math.isnan(diff):
        return "open"
    return "confirmed" if (diff > 0) == (c.expect == ">") else "contradicted"


def _verdict(rule: str, outcomes: Sequence[str]) -> str:
    if not outcomes:
        return "n/a"
    if "contradicted" in outcomes:
        return "refuted"
    if rule == "all":
        return "holds" if all(o == "confirmed" for o in outcomes) else "undecided"
    return "holds" if "confirmed" in outcomes else "undecided"


def evaluate_claims(
    results: pd.DataFrame,
    *,
    alpha: float = ALPHA,
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = 0,
    margin: float = SIMILAR_LATE_MARGIN,
    keys: Sequence[str] = TRIP_KEYS,
    claims: Sequence[Claim] | None = None,
) -> pd.DataFrame:
    """One row per claim component (a claim without components: one ``n/a`` row).

    Columns: ``claim``, ``verdict`` (of the claim), ``rule``, ``metric``, ``a``, ``b``,
    ``expect``, ``n_pairs``, ``mean_a``, ``mean_b``, ``diff`` (a − b), ``lo``/``hi`` (95 %
    two-way cluster bootstrap interval, not adjusted), ``p`` (two-sided; for ``woke`` the
    larger of bootstrap and McNemar exact), ``p_holm``, ``p_equiv``/``p_equiv_holm`` (TOST
    within ±``margin``, ``≈`` components only), ``outcome``, ``method``. Holm runs over
    every non-NaN p and p_equiv in the table. ``claims``: default :func:`paper_claims`.
    """
    if claims is None:
        from analysis.stats import sorted_controllers

        claims = paper_claims(sorted_controllers(results["controller"]), _agents(results))
    rows: list[dict[str, object]] = []
    for cl in claims:
        if not cl.components:
            rows.append({"claim": cl.text, "rule": cl.rule, "metric": None, "a": None,
                         "b": None, "expect": None, "n_pairs": 0, "p": math.nan,
                         "p_equiv": math.nan, "method": "a controller it needs is missing"})
            continue
        for c in cl.components:
            pc = paired_comparison(results, c.a, c.b, c.metric, keys=keys, n_boot=n_boot,
                                   seed=seed)
            p_equiv = math.nan
            if c.expect == "≈":
                p_equiv = max(bootstrap_one_sided_p(pc.boot, -margin, "greater"),
                              bootstrap_one_sided_p(pc.boot, margin, "less"))
            rows.append({"claim": cl.text, "rule": cl.rule, "metric": c.metric, "a": c.a,
                         "b": c.b, "expect": c.expect, "n_pairs": pc.n_pairs,
                         "mean_a": pc.mean_a, "mean_b": pc.mean_b, "diff": pc.diff,
                         "lo": pc.lo, "hi": pc.hi, "p": pc.p, "p_equiv": p_equiv,
                         "method": pc.method})
    df = pd.DataFrame(rows)
    for col in ("mean_a", "mean_b", "diff", "lo", "hi"):
        if col not in df:
            df[col] = math.nan
    adjusted = holm(np.r_[df["p"].to_numpy(float), df["p_equiv"].to_numpy(float)])
    df["p_holm"] = adjusted[: len(df)]
    df["p_equiv_holm"] = adjusted[len(df):]
    comps = {(c.metric, c.a, c.b, c.expect): c for cl in claims for c in cl.components}
    df["outcome"] = [
        None if pd.isna(r.metric) else _outcome(comps[r.metric, r.a, r.b, r.expect], r.diff,
                                               r.p_holm, r.p_equiv_holm, alpha)
        for r in df.itertuples()
    ]
    verdicts = {cl.text: _verdict(cl.rule, list(df.loc[(df["claim"] == cl.text)
                                                       & df["outcome"].notna(), "outcome"]))
                for cl in claims}
    df.insert(1, "verdict", df["claim"].map(verdicts))
    return df


def check_claims(results: pd.DataFrame, **kwargs: object) -> dict[str, str]:
    """Each claim → ``"holds"``, ``"refuted"``, ``"undecided"`` or ``"n/a"``
    (:func:`evaluate_claims`; keyword arguments pass through)."""
    df = evaluate_claims(results, **kwargs)  # type: ignore[arg-type]
    return dict(zip(df["claim"], df["verdict"], strict=True))


def format_claims(table: pd.DataFrame, alpha: float = ALPHA) -> str:
    """The :func:`evaluate_claims` table as text: a verdict per claim, then per component
    the difference with its 95 % interval, p and Holm-adjusted p."""
    n_tests = int(table["p"].notna().sum() + table["p_equiv"].notna().sum())
    lines = [f"\npaper claims (paired tests on shared trips, 95 % two-way cluster bootstrap "
             f"intervals; decided at Holm-adjusted alpha = {alpha:g} over {n_tests} tests):"]
    for claim, g in table.groupby("claim", sort=False):
        lines.append(f"  {g['verdict'].iloc[0].upper():<10} {claim}")
        for r in g.itertuples():
            if pd.isna(r.metric):
                continue
            line = (f"      {r.metric} {r.a} - {r.b} = {r.diff:+.3f} [{r.lo:+.3f}, {r.hi:+.3f}]"
                    f"  (expect {r.expect}, n={int(r.n_pairs)})  p={r.p:.3g}  "
                    f"Holm p={r.p_holm:.3g}")
            if r.expect == "≈":
                line += f"  equiv. p={r.p_equiv:.3g} Holm {r.p_equiv_holm:.3g}"
            lines.append(f"{line}  -> {r.outcome}")
    return "\n".join(lines)


def print_claims(results: pd.DataFrame, **kwargs: object) -> dict[str, str]:
    """Print each controller's late and wake-up rates with 95 % intervals, then the claims'
    verdicts (:func:`evaluate_claims`); returns claim → verdict."""
    s = controller_summary(results)
    method = s["ci_method"].iloc[0] if len(s) else ""
    print(f"\n95 % intervals: {method}; wake-up rate: that interval united with "
          "Clopper-Pearson")
    print("controller            trips  late rate [95% CI]      wake-up rate [95% CI]")
    for _, r in s.iterrows():
        print(
            f"{r.controller:<20} {int(r.n_trips):>5}  {r.late_rate_mean:5.2f} "
            f"[{r.late_rate_lo:4.2f}, {r.late_rate_hi:4.2f}]     {r.wake_rate:5.2f} "
            f"[{r.wake_rate_lo:4.2f}, {r.wake_rate_hi:4.2f}]"
        )
    table = evaluate_claims(results, **kwargs)  # type: ignore[arg-type]
    print(format_claims(table, float(kwargs.get("alpha", ALPHA))))  # type: ignore[arg-type]
    return dict(zip(table["claim"], table["verdict"], strict=True))
