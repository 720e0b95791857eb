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

Which agents are tested is explicit (:data:`analysis.labels.AGENT_ROLES`): the paper's
set-up agents (``LSTM``, ``TF``) and, as a separate labelled set, the generalisation agents
(``LSTM-gen``, ``TF-gen``); each set's claims name the controller labels they test, and
PPO agents under other labels (found by their ``spec``) form a third set. Nothing depends on
the table's row order. The table is first pooled over training seeds
(:func:`analysis.labels.pool_training_seeds`): an agent trained with several seeds
(``LSTM``, ``LSTM.seed1``, ``LSTM.seed2``) is tested as one agent over all its seeds, its
intervals and p-values from the bootstrap that resamples training seeds as a third crossed
factor (:func:`analysis.stats.paired_comparison`).

A bootstrap p-value cannot fall below its resampling floor 2/(B + 1)
(:func:`analysis.stats.bootstrap_p_floor`; 1/(B + 1) for the one-sided TOST tests). B is
therefore derived from the number m of tests (:func:`analysis.stats.required_n_boot`: the
floor lies a factor :data:`analysis.stats.P_FLOOR_HEADROOM` below Holm's strictest
threshold α/m), and a p at its floor is printed as ``≤ floor``, its Holm-adjusted value as
``≤`` that value (:func:`analysis.stats.holm_bounds`).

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

from analysis.labels import (
    AGENT_ROLES,
    TRAINING_SEED,
    pool_training_seeds,
    seed_label,
    training_seeds,
)
from analysis.stats import (
    DEFAULT_N_BOOT,
    TRIP_KEYS,
    bootstrap_one_sided_p,
    bootstrap_p_floor,
    controller_summary,
    format_p,
    holm_with_bounds,
    paired_comparison,
    per_seed_summary,
    required_n_boot,
    sorted_controllers,
)

#: Family-wise significance level of the claims' tests.
ALPHA = 0.05
#: Invented: the largest difference in mean late rate (a ratio, no unit) still "similar".
SIMILAR_LATE_MARGIN = 0.05

VERDICTS = ("holds", "refuted", "undecided", "n/a")

#: The ``group`` of the baseline claims (those without agents).
BASELINE_GROUP = "baselines"
#: The name of the set of PPO agents found by their spec under no role's label.
OTHER_AGENTS = "other PPO agents (found by their spec)"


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
    """A claim: its text, its components, how they combine (``"all"`` or ``"pareto"``) and
    the set of agents it belongs to (``group``: :data:`BASELINE_GROUP` or an
    :class:`AgentSet`'s name)."""

    text: str
    components: tuple[Component, ...]
    rule: str = "all"
    group: str = BASELINE_GROUP


@dataclass(frozen=True)
class AgentSet:
    """A named set of agents to test: ``name`` and (network, controller label) pairs."""

    name: str
    agents: tuple[tuple[str, str], ...]


def paper_claims(controllers: Sequence[str],
                 agent_sets: Sequence[AgentSet] = ()) -> list[Claim]:
    """The paper's §V-B claims for the controllers present, each agent set's claims with it
    as their ``group`` (:func:`agent_sets` finds them in a table).

    Without all three baselines (``actn:2``, ``actn:8``, ``rand``) the baseline claims are
    one ``n/a`` claim with no components. Per agent set: each agent "trades off better"
    than each baseline present, and — when the set holds exactly one LSTM and one
    Transformer — the LSTM wakes the infant less than the Transformer at similar lateness.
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
    for group in agent_sets:
        for _, name in group.agents:
            for b in baselines:
                claims.append(Claim(
                    f"{name} trades off better than {b} (Pareto: no later, no more "
                    "wake-ups, better on one)",
                    (Component("late_rate", name, b, "<"), Component("woke", name, b, "<")),
                    rule="pareto", group=group.name))
        lstms = [label for policy, label in group.agents if policy == "lstm"]
        tfs = [label for policy, label in group.agents if policy == "transformer"]
        if len(lstms) == 1 and len(tfs) == 1:
            lstm, tf = lstms[0], tfs[0]
            claims.append(Claim(
                f"{lstm} wakes the infant less than {tf} at similar lateness",
                (Component("woke", lstm, tf, "<"), Component("late_rate", lstm, tf, "≈")),
                group=group.name))
    return claims


def agent_sets(results: pd.DataFrame) -> list[AgentSet]:
    """The sets of agents a results table holds, in a fixed order whatever its row order.

    First each role of :data:`analysis.labels.AGENT_ROLES` whose labels are present (the
    paper's set-up agents, then the generalisation agents; a role's label is present when
    the table, pooled over training seeds, has rows under it). Then, if any, the PPO agents
    under other labels, found by their ``spec`` (``ppo-<network>:…``; labels in
    :func:`analysis.stats.sorted_controllers` order).
    """
    have = set(pool_training_seeds(results[["controller"]])["controller"].astype(str))
    sets: list[AgentSet] = []
    taken: set[str] = set()
    for role in AGENT_ROLES:
        present = tuple((policy, label) for policy, label in role.agents if label in have)
        taken |= {label for _, label in role.agents}
        if present:
            sets.append(AgentSet(role.name, present))
    if "spec" in results:
        pooled = pool_training_seeds(results[["controller", "spec"]])
        found: dict[str, str] = {}
        for label, spec in pooled[["controller", "spec"]].drop_duplicates().itertuples(
                index=False):
            for policy in ("lstm", "transformer", "mlp"):
                if str(spec).startswith(f"ppo-{policy}:") and str(label) not in taken:
                    found[str(label)] = policy
        if found:
            sets.append(AgentSet(OTHER_AGENTS, tuple(
                (found[label], label) for label in sorted_controllers(found))))
    return sets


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


def _row_labels(pooled: pd.DataFrame, name: str) -> str:
    """The row labels (:func:`analysis.labels.seed_label`) a pooled controller stands for,
    comma-separated in training-seed order."""
    g = pooled[pooled["controller"].astype(str) == name]
    seeds = sorted({int(t) for t in g[TRAINING_SEED]}) if len(g) else [0]
    return ", ".join(seed_label(name, t) for t in seeds)


def n_tests(claims: Sequence[Claim]) -> int:
    """How many tests Holm's correction runs over for ``claims``: one per component, and a
    second (the equivalence test) per ``≈`` component."""
    return sum(1 + (c.expect == "≈") for cl in claims for c in cl.components)


def evaluate_claims(
    results: pd.DataFrame,
    *,
    alpha: float = ALPHA,
    n_boot: int | None = None,
    seed: int = 0,
    margin: float = SIMILAR_LATE_MARGIN,
    keys: Sequence[str] = TRIP_KEYS,
    claims: Sequence[Claim] | None = None,
) -> pd.DataFrame:
    """One row per claim component (a claim without components: one ``n/a`` row).

    The table is pooled over training seeds first (:func:`analysis.labels.
    pool_training_seeds`); ``claims``: default :func:`paper_claims` for the table's
    :func:`agent_sets`. ``n_boot``: the least number of bootstrap resamples per test
    (default :data:`analysis.stats.DEFAULT_N_BOOT`); raised to
    :func:`analysis.stats.required_n_boot` for the m tests (:func:`n_tests`) at ``alpha``
    so that the resampling floor of p lies well below α/m.

    Columns: ``group`` (the agent set, or :data:`BASELINE_GROUP`), ``claim``, ``verdict``
    (of the claim), ``rule``, ``metric``, ``a``, ``b``, ``a_labels``/``b_labels`` (the row
    labels each side pools, e.g. ``"LSTM, LSTM.seed1, LSTM.seed2"``), ``expect``,
    ``n_pairs`` (shared trips), ``training_seeds_a``/``_b``, ``mean_a``, ``mean_b``,
    ``diff`` (a − b), ``lo``/``hi`` (95 % cluster bootstrap interval, not adjusted; three-way
    for a pooled side), ``p`` (two-sided; for ``woke`` of unpooled controllers the larger of
    bootstrap and McNemar exact), ``p_floor`` (its resampling floor 2/(B + 1)), ``p_holm``,
    ``p_holm_bound`` (True: the adjusted p is only an upper bound, computed from a p at its
    floor), ``p_equiv``/``p_equiv_floor``/``p_equiv_holm``/``p_equiv_holm_bound`` (TOST
    within ±``margin``, ``≈`` components only; floor 1/(B + 1)), ``outcome``, ``method``,
    ``n_boot`` (B used). Holm runs over every non-NaN p and p_equiv in the table.
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha!r}")
    if n_boot is not None and (isinstance(n_boot, bool) or not isinstance(n_boot, int)
                               or n_boot < 1):
        raise ValueError(f"n_boot must be an integer >= 1 or None, got {n_boot!r}")
    pooled = pool_training_seeds(results)
    if claims is None:
        claims = paper_claims(sorted_controllers(pooled["controller"]), agent_sets(results))
    m = n_tests(claims)
    boot_n = max(DEFAULT_N_BOOT if n_boot is None else n_boot,
                 required_n_boot(m, alpha) if m else 1)
    rows: list[dict[str, object]] = []
    for cl in claims:
        if not cl.components:
            rows.append({"group": cl.group, "claim": cl.text, "rule": cl.rule, "metric": None,
                         "a": None, "b": None, "expect": None, "n_pairs": 0, "p": math.nan,
                         "p_floor": math.nan, "p_equiv": math.nan, "p_equiv_floor": math.nan,
                         "method": "a controller it needs is missing"})
            continue
        for c in cl.components:
            pc = paired_comparison(pooled, c.a, c.b, c.metric, keys=keys, n_boot=boot_n,
                                   seed=seed)
            p_equiv = p_equiv_floor = math.nan
            if c.expect == "≈":
                p_equiv = max(bootstrap_one_sided_p(pc.boot, -margin, "greater"),
                              bootstrap_one_sided_p(pc.boot, margin, "less"))
                p_equiv_floor = bootstrap_p_floor(pc.boot, sides=1)
            rows.append({"group": cl.group, "claim": cl.text, "rule": cl.rule,
                         "metric": c.metric, "a": c.a, "b": c.b,
                         "a_labels": _row_labels(pooled, c.a),
                         "b_labels": _row_labels(pooled, c.b), "expect": c.expect,
                         "n_pairs": pc.n_pairs, "training_seeds_a": pc.training_seeds_a,
                         "training_seeds_b": pc.training_seeds_b,
                         "mean_a": pc.mean_a, "mean_b": pc.mean_b, "diff": pc.diff,
                         "lo": pc.lo, "hi": pc.hi, "p": pc.p, "p_floor": pc.p_floor,
                         "p_equiv": p_equiv, "p_equiv_floor": p_equiv_floor,
                         "method": pc.method})
    df = pd.DataFrame(rows)
    for col in ("mean_a", "mean_b", "diff", "lo", "hi"):
        if col not in df:
            df[col] = math.nan
    for col in ("a_labels", "b_labels"):
        if col not in df:
            df[col] = None
    for col in ("training_seeds_a", "training_seeds_b"):
        df[col] = df[col].fillna(0).astype(int) if col in df else 0
    p_all = np.r_[df["p"].to_numpy(float), df["p_equiv"].to_numpy(float)]
    floors = np.r_[df["p_floor"].to_numpy(float), df["p_equiv_floor"].to_numpy(float)]
    adjusted, bound = holm_with_bounds(p_all, floors)
    df["p_holm"] = adjusted[: len(df)]
    df["p_holm_bound"] = bound[: len(df)]
    df["p_equiv_holm"] = adjusted[len(df):]
    df["p_equiv_holm_bound"] = bound[len(df):]
    comps = {(c.metric, c.a, c.b, c.expect): c for cl in claims for c in cl.components}
    df["outcome"] = [
        None if pd.isna(r.metric) else _outcome(comps[r.metric, r.a, r.b, r.expect], r.diff,
                                               r.p_holm, r.p_equiv_holm, alpha)
        for r in df.itertuples()
    ]
    verdicts = {cl.text: _verdict(cl.rule, list(df.loc[(df["claim"] == cl.text)
                                                       & df["outcome"].notna(), "outcome"]))
                for cl in claims}
    df.insert(2, "verdict", df["claim"].map(verdicts))
    df["n_boot"] = boot_n
    return df


def check_claims(results: pd.DataFrame, **kwargs: object) -> dict[str, str]:
    """Each claim → ``"holds"``, ``"refuted"``, ``"undecided"`` or ``"n/a"``
    (:func:`evaluate_claims`; keyword arguments pass through)."""
    df = evaluate_claims(results, **kwargs)  # type: ignore[arg-type]
    return dict(zip(df["claim"], df["verdict"], strict=True))


def _group_header(g: pd.DataFrame) -> str:
    """A group's heading: its name and, per agent it tests, the row labels it pools."""
    name = g["group"].iloc[0]
    if name == BASELINE_GROUP:
        return f"  [{name}]"
    agents: dict[str, tuple[str, int]] = {}
    for r in g.itertuples():
        if pd.isna(r.metric):
            continue
        agents.setdefault(str(r.a), (str(r.a_labels), int(r.training_seeds_a)))
    parts = [f"{a} = {labels}" + (f" ({k} training seeds, pooled)" if k > 1 else "")
             for a, (labels, k) in agents.items()]
    return f"  [{name}] tests: " + "; ".join(parts)


def _is(p_text: str) -> str:
    """``"=0.012"`` for a measured p, ``" ≤ 0.0002"`` for a bound (:func:`format_p`)."""
    return f" {p_text}" if p_text.startswith("≤") else f"={p_text}"


def format_claims(table: pd.DataFrame, alpha: float = ALPHA) -> str:
    """The :func:`evaluate_claims` table as text: per group of agents its heading (the
    controller labels it tests), then a verdict per claim, then per component the
    difference with its 95 % interval, p and Holm-adjusted p (``≤ x`` where the resampling
    floor limits them, :func:`analysis.stats.format_p`)."""
    m = int(table["p"].notna().sum() + table["p_equiv"].notna().sum())
    b = int(table["n_boot"].iloc[0]) if "n_boot" in table and len(table) else 0
    lines = [f"\npaper claims (paired tests on shared trips, 95 % cluster bootstrap intervals "
             f"— three-way with training seeds for pooled agents; decided at Holm-adjusted "
             f"alpha = {alpha:g} over {m} tests)"]
    if m and b:
        lines.append(f"  B = {b} resamples per test: a two-sided p is at least 2/(B+1) = "
                     f"{2 / (b + 1):.2g}, below alpha/m = {alpha / m:.2g}; a p at that floor "
                     "prints as '≤'")
    for _, grp in table.groupby("group", sort=False):
        lines.append(_group_header(grp))
        for claim, g in grp.groupby("claim", sort=False):
            lines.append(f"  {g['verdict'].iloc[0].upper():<10} {claim}")
            for r in g.itertuples():
                if pd.isna(r.metric):
                    continue
                line = (f"      {r.metric} {r.a} - {r.b} = {r.diff:+.3f} "
                        f"[{r.lo:+.3f}, {r.hi:+.3f}]  (expect {r.expect}, n={int(r.n_pairs)})"
                        f"  p{_is(format_p(r.p, r.p_floor))}  "
                        f"Holm p{_is(format_p(r.p_holm, bound=bool(r.p_holm_bound)))}")
                if r.expect == "≈":
                    line += (f"  equiv. p{_is(format_p(r.p_equiv, r.p_equiv_floor))} Holm "
                             f"p{_is(format_p(r.p_equiv_holm, bound=bool(r.p_equiv_holm_bound)))}")
                lines.append(f"{line}  -> {r.outcome}")
    return "\n".join(lines)


def print_claims(results: pd.DataFrame, **kwargs: object) -> dict[str, str]:
    """Print each controller's late and wake-up rates with 95 % intervals (an agent pooled
    over its training seeds: the three-factor interval, then one line per seed), then the
    claims' verdicts (:func:`evaluate_claims`); returns claim → verdict."""
    pooled = pool_training_seeds(results)
    s = controller_summary(pooled)
    methods = list(dict.fromkeys(s["ci_method"])) if len(s) else []
    print(f"\n95 % intervals: {'; '.join(methods)} ('*': pooled over training seeds); "
          "wake-up rate: that interval united with Clopper-Pearson")
    print("controller            trips  late rate [95% CI]      wake-up rate [95% CI]")

    def line(label: str, r: object) -> str:
        return (f"{label:<20} {int(r.n_trips):>5}  {r.late_rate_mean:5.2f} "
                f"[{r.late_rate_lo:4.2f}, {r.late_rate_hi:4.2f}]     {r.wake_rate:5.2f} "
                f"[{r.wake_rate_lo:4.2f}, {r.wake_rate_hi:4.2f}]")

    multi = [str(c) for c, g in pooled.groupby("controller") if training_seeds(g) > 1]
    seeds = (per_seed_summary(pooled[pooled["controller"].astype(str).isin(multi)])
             if multi else None)
    for r in s.itertuples():
        star = "*" if r.n_training_seeds > 1 else ""
        print(line(f"{r.controller}{star}", r))
        if seeds is not None and r.n_training_seeds > 1:
            for q in seeds[seeds["agent"] == r.controller].itertuples():
                print(line(f"  {q.controller}", q))
    table = evaluate_claims(results, **kwargs)  # type: ignore[arg-type]
    print(format_claims(table, float(kwargs.get("alpha", ALPHA))))  # type: ignore[arg-type]
    return dict(zip(table["claim"], table["verdict"], strict=True))
