"""Regret against the bound: a paired difference with the cluster interval of the experiment."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from analysis.regret import regret_table


def _results(gap: float, late_gap: float) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    rows = []
    for setting in range(6):
        for seed in range(8):
            r = rng.uniform(2.0, 4.0)
            late = rng.uniform(0.0, 0.5)
            noise = rng.normal(0.0, 0.05)
            rows.append({"controller": "oracle", "setting": setting, "seed": seed,
                         "accumulated_reward": r, "late_rate_route": late})
            rows.append({"controller": "A", "setting": setting, "seed": seed,
                         "accumulated_reward": r - gap + noise,
                         "late_rate_route": late + late_gap + noise})
    return pd.DataFrame(rows)


def test_regret_recovers_the_gap_with_an_interval_around_it() -> None:
    t = regret_table(_results(0.7, 0.1), "oracle", n_boot=2000)
    row = t.set_index("controller").loc["A"]
    assert row["reward_regret"] == pytest.approx(0.7, abs=0.03)
    assert row["reward_regret_lo"] < row["reward_regret"] < row["reward_regret_hi"]
    assert row["reward_regret_hi"] - row["reward_regret_lo"] < 0.1
    assert row["late_gap"] == pytest.approx(0.1, abs=0.03)
    assert row["late_gap_lo"] < row["late_gap"] < row["late_gap_hi"]
    assert row["n_pairs"] == 48


def test_equal_controllers_have_zero_regret_and_unknown_oracle_is_refused() -> None:
    df = _results(0.0, 0.0)
    same = df[df["controller"] == "oracle"].assign(controller="B")
    t = regret_table(pd.concat([df, same]), "oracle", ["B"], n_boot=200)
    assert t["reward_regret"].iloc[0] == 0.0
    assert t["late_gap"].iloc[0] == 0.0
    with pytest.raises(ValueError, match="'best' is not among"):
        regret_table(df, "best")


def test_between_runs_pairs_trips_across_two_result_tables() -> None:
    from analysis.regret import between_runs

    base = _results(0.0, 0.0)
    changed = base.copy()
    changed.loc[changed["controller"] == "A", "late_rate_route"] += 0.2
    t = between_runs(base, changed, ["late_rate_route"], n_boot=500).set_index("controller")
    assert t.loc["A", "late_rate_route_diff"] == pytest.approx(0.2, abs=1e-12)
    assert t.loc["oracle", "late_rate_route_diff"] == 0.0
    assert t.loc["A", "n_pairs"] == 48
    with pytest.raises(ValueError, match="share no controller"):
        between_runs(base, base.assign(controller="Z"))
