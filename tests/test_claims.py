"""The paper's claims as tests (analysis.claims): holds / refuted / undecided, printed with
differences and intervals."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from analysis import claims
from analysis.claims import Claim, Component, check_claims, evaluate_claims, print_claims

SPECS = {"actn:2": "actn:2", "actn:8": "actn:8", "rand": "rand", "LSTM": "ppo-lstm:a",
         "TF": "ppo-transformer:b"}


def table(effects: dict[str, tuple[float, float]], seed: int = 0, n: int = 8) -> pd.DataFrame:
    """n x n crossed trips per controller: late = mean + setting + seed effect + noise,
    woke ~ Bernoulli(rate); the setting and seed effects are shared by every controller."""
    rng = np.random.default_rng(seed)
    a, b = rng.normal(0, 0.2, n), rng.normal(0, 0.2, n)
    rows = []
    for ctrl, (late, wake) in effects.items():
        for st in range(n):
            for sd in range(n):
                rows.append({"controller": ctrl, "spec": SPECS.get(ctrl, ctrl), "setting": st,
                             "seed": sd, "rel_max_movement": 0.5,
                             "late_rate": max(0.0, late + a[st] + b[sd] + 0.05 * rng.normal()),
                             "woke": bool(rng.random() < wake)})
    return pd.DataFrame(rows)


PAPER_LIKE = {"actn:2": (1.5, 0.0), "actn:8": (0.3, 0.9), "rand": (0.9, 0.45)}


def test_clear_differences_hold_and_reversed_ones_are_refuted() -> None:
    v = check_claims(table(PAPER_LIKE), n_boot=2000)
    assert v == {"Actn8 wakes the infant most": "holds", "Actn2 is latest": "holds",
                 "Rand between Actn2 and Actn8 on wake-up rate": "holds",
                 "Rand between Actn2 and Actn8 on late rate": "holds"}
    # swap the roles of Actn2 and Actn8: every claim is contradicted
    swapped = table({"actn:2": (0.3, 0.9), "actn:8": (1.5, 0.0), "rand": (0.9, 0.45)})
    assert set(check_claims(swapped, n_boot=2000).values()) == {"refuted"}


def test_a_tie_is_undecided_not_holds() -> None:
    # Rand identical to Actn8 on both metrics: "between" cannot be shown either way
    t = table(PAPER_LIKE)
    a8 = t[t.controller == "actn:8"]
    t = pd.concat([t[t.controller != "rand"], a8.assign(controller="rand", spec="rand")])
    v = check_claims(t, n_boot=1000)
    assert v["Rand between Actn2 and Actn8 on late rate"] == "undecided"
    assert v["Rand between Actn2 and Actn8 on wake-up rate"] == "undecided"
    # the exact tie is a p of 1, never a significant difference
    df = evaluate_claims(t, n_boot=1000)
    tie = df[(df.a == "rand") & (df.b == "actn:8")]
    assert (tie["diff"] == 0).all() and (tie["p"] == 1).all() and (tie.outcome == "open").all()
    # "Actn8 wakes most" is then not shown either (tied with Rand)
    assert v["Actn8 wakes the infant most"] == "undecided"


def test_holm_runs_over_every_test_and_agents_are_compared() -> None:
    eff = PAPER_LIKE | {"LSTM": (0.6, 0.05), "TF": (0.6, 0.5)}
    df = evaluate_claims(table(eff), n_boot=2000)
    p = np.r_[df.p.to_numpy(float), df.p_equiv.to_numpy(float)]
    p = p[~np.isnan(p)]
    m = p.size
    assert m == len(df) + 1  # one equivalence test (LSTM ~ TF on late rate)
    # Holm-adjusted >= raw, and the smallest is scaled by m
    assert (df.p_holm >= df.p - 1e-12).all()
    assert df.p_holm.min() == pytest.approx(min(1.0, m * df.p.min()))
    v = dict(zip(df.claim, df.verdict, strict=True))
    assert v["LSTM trades off better than actn:2 (Pareto: no later, no more wake-ups, "
             "better on one)"] == "holds"
    assert v["TF trades off better than actn:8 (Pareto: no later, no more wake-ups, "
             "better on one)"] == "refuted"  # later than Actn8
    assert v["LSTM wakes the infant less than TF at similar lateness"] == "holds"


def test_equivalence_needs_the_margin() -> None:
    eff = PAPER_LIKE | {"LSTM": (0.6, 0.05), "TF": (0.9, 0.5)}
    v = check_claims(table(eff), n_boot=2000)
    assert v["LSTM wakes the infant less than TF at similar lateness"] == "refuted"
    # an n/a claim when a baseline is missing
    t = table({"actn:2": (1.0, 0.1), "actn:8": (0.2, 0.8)})
    assert check_claims(t, n_boot=200) == {"baseline claims": "n/a"}


def test_custom_claim_rules() -> None:
    t = table(PAPER_LIKE)
    one = (Claim("x", (Component("late_rate", "actn:2", "actn:8", ">"),
                       Component("woke", "actn:2", "actn:8", ">")), rule="pareto"),)
    assert set(evaluate_claims(t, claims=one, n_boot=1000).verdict) == {"refuted"}
    one = (Claim("y", (Component("late_rate", "actn:2", "actn:8", ">"),)),)
    assert set(evaluate_claims(t, claims=one, n_boot=1000).verdict) == {"holds"}


def test_print_claims_shows_verdicts_differences_and_intervals(capsys) -> None:
    t = table(PAPER_LIKE)
    t = pd.concat([t[t.controller != "rand"],
                   t[t.controller == "actn:8"].assign(controller="rand", spec="rand")])
    out = print_claims(t, n_boot=500)
    text = capsys.readouterr().out
    assert "two-way cluster bootstrap" in text and "Holm" in text
    for verdict in ("HOLDS", "UNDECIDED"):
        assert verdict in text
    assert out["Actn2 is latest"] == "holds"
    # each component line: metric, a - b = diff [lo, hi], p, Holm p, outcome
    df = evaluate_claims(t, n_boot=500)
    r = df[(df.a == "actn:2") & (df.b == "actn:8")].iloc[0]
    assert f"late_rate actn:2 - actn:8 = {r['diff']:+.3f} [{r.lo:+.3f}, {r.hi:+.3f}]" in text
    assert "-> confirmed" in text and "-> open" in text
    assert claims.ALPHA == 0.05
