"""Whole-route lateness: with ``sleep.on_wake = "continue"`` the trip is driven to the route's
end; its first wake-up and its paper late rate equal those of the terminating run."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from analysis.metrics import METRIC_KEYS, trip_metrics
from controllers.base import Controller
from controllers.episode import run_episode
from envs.config import ConfigError, make_env_config
from envs.gym.env import SleepCruiseEnv
from envs.gym.reward import late_rate
from toolkit import runner

CFG = {"route": {"length_m": 1800.0, "checkpoint_spacing_m": 300.0}}
SCHEDULES = {
    "wake-first": [10.0],  # launch at level 10: wakes in section 0
    "wake-later": [2.0, 2.0, 10.0, 2.0, 10.0, 2.0],  # first wake-up in section 2
    "calm": [1.0],  # never wakes
}


class Schedule(Controller):
    """Levels in a fixed order (the last one repeats)."""

    def __init__(self, levels: list[float]) -> None:
        self.levels = levels
        self.i = 0

    def reset(self, seed: int | None = None) -> None:
        self.i = 0

    def act(self, observation, info) -> float:
        lvl = self.levels[min(self.i, len(self.levels) - 1)]
        self.i += 1
        return lvl


def _drive(levels: list[float], seed: int, on_wake: str):
    env = SleepCruiseEnv(CFG, sleep__on_wake=on_wake)
    ep = run_episode(Schedule(levels), env, seed=seed)
    return ep, trip_metrics(ep.record, 2.0)


@pytest.mark.parametrize("name", sorted(SCHEDULES))
@pytest.mark.parametrize("seed", [0, 3])
def test_continue_drives_the_whole_route_and_keeps_the_paper_numbers(name, seed) -> None:
    term, mt = _drive(SCHEDULES[name], seed, "terminate")
    cont, mc = _drive(SCHEDULES[name], seed, "continue")
    n_route = cont.record.meta["n_sections_route"]
    # continue: the route is always driven to its end
    assert cont.sections == n_route and cont.truncated and not cont.terminated
    assert len(cont.record.sections) == n_route
    # the same first wake-up, the same paper late rate, the same paper verdict
    assert mc["woke"] == mt["woke"]
    assert mc["first_wake_section"] == mt["wake_section"] == mc["wake_section"]
    if mt["woke"]:
        assert name != "calm"
        assert term.terminated and term.sections == mt["wake_section"] + 1
        assert mc["first_wake_time_s"] == mt["wake_time_s"]
        assert mc["wake_count"] >= 1 and mt["wake_count"] == 1
        assert math.isnan(mt["late_rate_route"])  # terminated before the route's end
    else:
        assert math.isnan(mc["first_wake_time_s"]) and mc["wake_count"] == 0
        assert mt["late_rate_route"] == mt["late_rate"]
        assert name == "calm"
    assert mc["late_rate"] == mt["late_rate"]
    assert cont.record.final_ata_s == term.record.final_ata_s  # the paper's final checkpoint
    assert term.record.end_ata_s == term.record.final_ata_s
    # the driven prefix is identical bit for bit (the sleep model does not steer the car)
    k = term.sections
    pd.testing.assert_frame_equal(
        cont.record.sections.iloc[:k].reset_index(drop=True),
        term.record.sections.reset_index(drop=True),
    )
    # whole-route lateness is at the route's end
    last = cont.record.sections.iloc[-1]
    assert mc["late_rate_route"] == late_rate(float(last["eta_s"]), float(last["ata_s"]))
    assert set(mc) == set(METRIC_KEYS)


def test_wake_count_counts_waking_sections_and_a_wake_in_a_later_section() -> None:
    ep, m = _drive(SCHEDULES["wake-later"], 0, "continue")
    woke = ep.record.sections["woke"].to_numpy(dtype=bool)
    assert m["first_wake_section"] == 2 and m["wake_count"] == int(woke.sum()) >= 2
    assert ep.info["wake_count"] == m["wake_count"]
    assert ep.info["first_wake_section"] == 2
    assert ep.info["first_wake_time_s"] == m["first_wake_time_s"]


def test_continue_mode_is_deterministic() -> None:
    a, _ = _drive(SCHEDULES["wake-later"], 1, "continue")
    b, _ = _drive(SCHEDULES["wake-later"], 1, "continue")
    pd.testing.assert_frame_equal(a.record.sections, b.record.sections)


def test_on_wake_is_validated_and_defaults_to_terminate() -> None:
    assert make_env_config().sleep.on_wake == "terminate"
    with pytest.raises(ConfigError, match=r"sleep\.on_wake = 'sometimes'"):
        make_env_config(sleep__on_wake="sometimes")


def test_runner_rows_carry_both_late_rates() -> None:
    cfg = make_env_config(CFG)
    assert runner._env_for(cfg, 0).sleep.on_wake == "continue"
    row = runner.run_trip(runner.TripKey("actn:10", 0, 0), cfg.model_dump_json())
    assert row["woke"] and row["wake_section"] == 0
    assert np.isfinite(row["late_rate_route"]) and row["wake_count"] >= 1
    assert row["n_sections"] == 6
    # the paper's late rate of the runner's row is that of a terminating run of the same trip
    env = SleepCruiseEnv(cfg, traffic__setting_index=0)
    term = run_episode(Schedule([10.0]), env, seed=0)
    assert row["late_rate"] == trip_metrics(term.record, 2.0)["late_rate"]
