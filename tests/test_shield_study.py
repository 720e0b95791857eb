"""The comfort shield study's statistics on synthetic trips with known effects, and its command
end to end on a tiny grid (``sleepcruise shield``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from toolkit.cli import app
from toolkit.shield_study import (
    EFFECT_METRICS,
    ShieldStudyOptions,
    effects_markdown,
    pool_seeds,
    pooled_effects,
    shield_effects,
    study_controllers,
)


def _trips(label: str, rng: np.random.Generator, *, woke: float, late: float, ret: float,
           jerk: float, interventions: float = np.nan) -> pd.DataFrame:
    """10 settings × 10 seeds of one controller with the given means (noise on late/return)."""
    rows = []
    for setting in range(10):
        for seed in range(10):
            rows.append({
                "controller": label, "setting": setting, "seed": 1000 + seed,
                "woke": bool(rng.random() < woke),
                "late_rate_route": late + 0.01 * rng.standard_normal(),
                "accumulated_reward": ret + 0.05 * rng.standard_normal(),
                "rms_jerk_mps3": jerk, "shield_intervention_rate": interventions,
                "shield_infeasible": 0.0 if np.isnan(interventions) else 2.0,
            })
    return pd.DataFrame(rows)


def test_shield_effects_recover_known_paired_differences() -> None:
    rng = np.random.default_rng(0)
    base = _trips("A", rng, woke=0.0, late=0.9, ret=2.0, jerk=0.6)
    shielded = base.assign(controller="A+shield", late_rate_route=base["late_rate_route"] + 0.05,
                           accumulated_reward=base["accumulated_reward"] + 0.3,
                           rms_jerk_mps3=0.5, shield_intervention_rate=0.1,
                           shield_infeasible=3.0)
    table = shield_effects(pd.concat([base, shielded], ignore_index=True), ["A"], n_boot=500)
    row = table.iloc[0]
    assert row["late_rate_route_diff"] == pytest.approx(0.05, abs=1e-12)
    assert row["accumulated_reward_diff"] == pytest.approx(0.3, abs=1e-12)
    assert row["rms_jerk_mps3_diff"] == pytest.approx(-0.1, abs=1e-12)
    assert row["woke_diff"] == 0.0
    # a constant paired shift: the interval collapses on it
    assert row["accumulated_reward_lo"] == pytest.approx(0.3, abs=1e-9)
    assert row["intervention_rate"] == pytest.approx(0.1)
    assert row["infeasible_per_trip"] == pytest.approx(3.0)
    assert row["n_pairs"] == 100
    text = effects_markdown(table)
    assert "| `A` | 0.00 → 0.00 |" in text and "+0.30 [+0.30, +0.30]" in text


def test_pooled_seeds_are_the_per_trip_mean_and_compare_paired() -> None:
    rng = np.random.default_rng(1)
    seeds = [_trips(f"S{k}", rng, woke=0.0, late=1.0, ret=1.0 + 0.2 * k, jerk=0.5)
             for k in range(3)]
    mpc = _trips("M", rng, woke=0.0, late=0.9, ret=1.5, jerk=0.5)
    results = pd.concat([*seeds, mpc], ignore_index=True)
    pooled = pool_seeds(results, {"S": ("S0", "S1", "S2")})
    s = pooled[pooled["controller"] == "S"].set_index(["setting", "seed"]).sort_index()
    by_seed = [g.set_index(["setting", "seed"]).sort_index()["accumulated_reward"]
               for g in seeds]
    assert np.allclose(s["accumulated_reward"], sum(by_seed) / 3)
    table = pooled_effects(results, {"S": ("S0", "S1", "S2")}, ["M"], n_boot=500)
    row = table.iloc[0]
    assert (row["a"], row["b"]) == ("S", "M")
    assert row["accumulated_reward_diff"] == pytest.approx(
        float(s["accumulated_reward"].mean()) - float(mpc["accumulated_reward"].mean()))
    assert row["accumulated_reward_hi"] < 0.0  # 1.2 against 1.5: clearly worse
    assert row["seed_returns_a"].count(",") == 2
    with pytest.raises(ValueError, match="no trips for"):
        pool_seeds(results, {"X": ("S0", "nobody")})


def test_every_base_controller_runs_with_and_without_the_shield() -> None:
    specs = study_controllers(ShieldStudyOptions(out=Path("unused")))
    labels = [s.split("=", 1)[0] for s in specs]
    assert len(labels) == len(set(labels))
    for label in ("Actn0", "Actn10", "rand", "LSTM", "TF-gen", "mpc-osqp", "mpc-casadi"):
        assert label in labels and f"{label}+shield" in labels
    assert "Actn8+shield=shield(actn:8)" in specs
    assert set(EFFECT_METRICS) >= {"woke", "late_rate_route", "accumulated_reward"}


def test_the_quick_study_end_to_end(tmp_path: Path) -> None:
    """``sleepcruise shield --quick`` on two trips: the tables name every row, the shield
    changes level 8's drive and never level 3's wake-ups, and a rerun resumes."""
    runner = CliRunner()
    args = ["shield", "--quick", "--settings", "1", "--seeds", "1000", "--workers", "1",
            "--n-boot", "200", "--out", str(tmp_path)]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    table = pd.read_csv(tmp_path / "shield_table.csv").set_index("controller")
    assert list(table.index) == ["Actn3", "Actn8", "mpc-osqp"]
    assert table.loc["Actn8", "intervention_rate"] > 0.05  # level 8 is filtered
    assert table.loc["Actn3", "woke_with"] == 0.0
    mm = pd.read_csv(tmp_path / "mismatch_table.csv")
    assert list(mm["controller"]) == ["mpc-osqp", "Actn8+shield", "Actn8+robust"]
    assert (tmp_path / "fig_shield_tradeoff.png").stat().st_size > 10_000
    again = runner.invoke(app, args)
    assert again.exit_code == 0 and "trips" in again.output


def test_a_bad_pool_is_one_clear_line(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["shield", "--quick", "--pool", "onlyname",
                                   "--out", str(tmp_path)])
    assert res.exit_code == 2
    assert "--pool 'onlyname': give NAME=LABEL1,LABEL2" in res.output
