"""The claims name the agents they test (analysis.claims, analysis.labels): the paper's
set-up agents and the generalisation agents as two labelled sets, each agent pooled over
its training seeds, independent of the table's row order; p-values at the resampling floor
printed as bounds."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from analysis import labels
from analysis.claims import ALPHA, agent_sets, evaluate_claims, n_tests, print_claims
from analysis.labels import AGENT_ROLES, seed_label
from analysis.stats import format_p, required_n_boot

PAPER, GEN = (r.name for r in AGENT_ROLES)
#: (late rate, wake-up probability): the set-up LSTM wakes less than the set-up TF, the
#: generalisation LSTM more than the generalisation TF — a mix-up of the two sets flips
#: the verdicts.
AGENTS = {"LSTM": (0.6, 0.05), "TF": (0.6, 0.6), "LSTM-gen": (0.6, 0.6),
          "TF-gen": (0.6, 0.05)}
BASELINES = {"actn:2": (1.5, 0.0), "actn:8": (0.3, 0.9), "rand": (0.9, 0.45)}
POLICY = {"LSTM": "lstm", "TF": "transformer", "LSTM-gen": "lstm", "TF-gen": "transformer"}


def table(n: int = 6, n_seeds: int = 3, seed: int = 0) -> pd.DataFrame:
    """Baselines and the four agents (each with ``n_seeds`` training seeds as row labels
    ``X``, ``X.seed1``, …) on n × n crossed trips sharing setting and seed effects."""
    rng = np.random.default_rng(seed)
    a, b = rng.normal(0, 0.2, n), rng.normal(0, 0.2, n)
    rows = []
    entries = [(c, c, e) for c, e in BASELINES.items()]
    entries += [(seed_label(c, t), f"ppo-{POLICY[c]}:runs/{c}/seed{t}",
                 (late + 0.005 * (t - 1), wake))
                for c, (late, wake) in AGENTS.items() for t in range(n_seeds)]
    for label, spec, (late, wake) in entries:
        for st in range(n):
            for sd in range(n):
                rows.append({"controller": label, "spec": spec, "setting": st, "seed": sd,
                             "rel_max_movement": 0.5,
                             "late_rate": max(0.0, late + a[st] + b[sd]
                                              + 0.02 * rng.normal()),
                             "woke": bool(rng.random() < wake)})
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def four() -> tuple[pd.DataFrame, pd.DataFrame]:
    t = table()
    return t, evaluate_claims(t)


def test_both_agent_sets_are_tested_under_their_own_labels(four) -> None:
    t, df = four
    assert [s.name for s in agent_sets(t)] == [PAPER, GEN]
    assert agent_sets(t)[0].agents == (("lstm", "LSTM"), ("transformer", "TF"))
    assert agent_sets(t)[1].agents == (("lstm", "LSTM-gen"), ("transformer", "TF-gen"))
    # groups in a fixed order, each testing exactly its own agents
    assert list(dict.fromkeys(df["group"])) == ["baselines", PAPER, GEN]
    for group, agents in ((PAPER, {"LSTM", "TF"}), (GEN, {"LSTM-gen", "TF-gen"})):
        g = df[df.group == group]
        assert set(g.a) == agents and len(g) == 2 * 3 * 2 + 2  # + the network claim
    v = dict(zip(df.claim, df.verdict, strict=True))
    assert v["LSTM wakes the infant less than TF at similar lateness"] == "holds"
    assert v["LSTM-gen wakes the infant less than TF-gen at similar lateness"] == "refuted"
    # every agent is pooled over its three training seeds, and says which rows it pools
    r = df[(df.a == "LSTM-gen") & (df.metric == "woke") & (df.b == "TF-gen")].iloc[0]
    assert r.a_labels == "LSTM-gen, LSTM-gen.seed1, LSTM-gen.seed2"
    assert (r.training_seeds_a, r.training_seeds_b, r.n_pairs) == (3, 3, 36)
    assert "training seed of LSTM-gen and TF-gen" in r.method
    pooled = labels.pool_training_seeds(t)
    exp = (pooled[pooled.controller == "LSTM-gen"].woke.mean()
           - pooled[pooled.controller == "TF-gen"].woke.mean())
    assert r["diff"] == pytest.approx(exp)
    base = df[(df.a == "actn:2") & (df.b == "actn:8")].iloc[0]
    assert base.a_labels == "actn:2" and base.training_seeds_a == 1
    assert not set(df.a.dropna()) & {"LSTM.seed1", "TF.seed2", "LSTM-gen.seed1"}


def test_row_order_changes_nothing(four) -> None:
    t, df = four
    shuffled = t.sample(frac=1.0, random_state=1).reset_index(drop=True)
    pd.testing.assert_frame_equal(evaluate_claims(shuffled), df)


def test_resamples_follow_the_number_of_tests(four) -> None:
    _, df = four
    m = int(df.p.notna().sum() + df.p_equiv.notna().sum())
    assert m == 38 == n_tests_of(df)
    b = required_n_boot(m, ALPHA)
    assert (df.n_boot == b).all() and 2 / (b + 1) < ALPHA / m
    assert np.allclose(df.p_floor.dropna(), 2 / (b + 1))
    # an explicit smaller n_boot is raised to what the family needs; a larger one is kept
    small = evaluate_claims(table(n=4, n_seeds=1), n_boot=200)
    m_small = int(small.p.notna().sum() + small.p_equiv.notna().sum())
    assert (small.n_boot == required_n_boot(m_small, ALPHA)).all()
    with pytest.raises(ValueError, match="n_boot must be an integer >= 1 or None, got 0"):
        evaluate_claims(table(n=3, n_seeds=1), n_boot=0)


def n_tests_of(df: pd.DataFrame) -> int:
    """n_tests over the claims the table holds (components with a metric)."""
    from analysis.claims import Claim, Component

    claims = [Claim(c, tuple(Component(r.metric, r.a, r.b, r.expect)
                             for r in g.itertuples() if isinstance(r.metric, str)))
              for c, g in df.groupby("claim", sort=False)]
    return n_tests(claims)


def test_p_at_the_floor_prints_as_a_bound(four, capsys) -> None:
    t, df = four
    # Actn2 vs Actn8 late rate: every replicate on one side -> p at its floor
    r = df[(df.a == "actn:2") & (df.b == "actn:8") & (df.metric == "late_rate")].iloc[0]
    assert r.p == pytest.approx(r.p_floor) and r.p_holm_bound
    print_claims(t)
    text = capsys.readouterr().out
    line = next(s for s in text.splitlines() if s.strip().startswith("late_rate actn:2 - "
                                                                       "actn:8"))
    assert f"  p {format_p(r.p, r.p_floor)}  " in line
    assert format_p(r.p, r.p_floor) == "≤ 0.000132"  # 2 / 15200, rounded up
    assert "Holm p ≤ " in line and "p=0.000" not in line
    # a measured p prints with "=": the generalisation agents' late rates are similar
    eq = next(s for s in text.splitlines() if s.strip().startswith("late_rate LSTM-gen - "
                                                                     "TF-gen"))
    assert "  p=" in eq
    # each set's heading names the labels it pools
    assert (f"[{PAPER}] tests: LSTM = LSTM, LSTM.seed1, LSTM.seed2 (3 training seeds, "
            "pooled); TF = TF, TF.seed1, TF.seed2 (3 training seeds, pooled)") in text
    assert f"[{GEN}] tests: LSTM-gen = LSTM-gen, LSTM-gen.seed1, LSTM-gen.seed2" in text
    # the per-controller table: pooled agents marked, their seeds listed under them
    assert "three-way cluster bootstrap (setting x seed x training seed)" in text
    assert "\nLSTM*" in text and "\n  LSTM.seed2" in text


def test_roles_match_the_reproductions_labels() -> None:
    from toolkit.repro import lineup, protocols

    paper, gen = AGENT_ROLES
    assert paper.labels() == lineup.AGENT_POLICIES
    tag = protocols.PROTOCOLS["generalisation"]
    assert gen.labels() == {p: f"{lab}-{tag}" for p, lab in lineup.AGENT_POLICIES.items()}
    # the seed helpers live in analysis.labels; lineup re-exports the same objects
    assert lineup.seed_label is labels.seed_label
    assert lineup.seed_of_label is labels.seed_of_label
    assert lineup.SEED_TAG == labels.SEED_TAG == ".seed"


def test_only_the_roles_present_are_tested() -> None:
    t = table(n=4, n_seeds=1)
    t = t[~t.controller.isin(["LSTM-gen", "TF-gen", "TF"])]
    df = evaluate_claims(t, n_boot=200)
    assert list(dict.fromkeys(df.group)) == ["baselines", PAPER]
    assert set(df[df.group == PAPER].a) == {"LSTM"}
    assert not df.claim.str.contains("wakes the infant less than").any()
    # a PPO agent under another label is found by its spec, as its own set
    extra = t[t.controller == "LSTM"].assign(controller="my-agent")
    sets = agent_sets(pd.concat([t, extra]))
    assert [(s.name, s.agents) for s in sets][1][1] == (("lstm", "my-agent"),)
