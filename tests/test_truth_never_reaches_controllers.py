"""No truth reaches a controller (issue 24): ``Controller.act`` gets only the info keys a car
could know (:mod:`controllers.observable`), never the true wrist peak or the wake flags; the
clairvoyant bound still gets the full info, and ``Episode.info`` stays full."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
import pytest

import sleepcruise
from controllers.base import Controller
from controllers.episode import run_episode
from controllers.observable import (
    OBSERVABLE_INFO_KEYS,
    OTHER_EXCLUDED_INFO_KEYS,
    TRUTH_INFO_KEYS,
    controller_info,
    observable_info,
)
from controllers.registry import make
from envs.gym.env import SleepCruiseEnv
from envs.vehicle.longitudinal import LongitudinalController

#: a short trip (three 200 m sections) on which the infant wakes in every section (a low
#: threshold, driving on after each wake-up): the truth keys then carry wake-ups to leak
WAKEFUL: dict[str, Any] = {
    "route": {"length_m": 600.0, "checkpoint_spacing_m": 200.0},
    "sleep": {"threshold_mps2": 0.05, "on_wake": "continue"},
}
SECTIONS = 3
TIMING_COLUMNS = ["decision_time_s"]  # wall-clock time of the low level's decisions


class Spy(Controller):
    """Drives as ``inner`` does and records every info it is handed (a copy of each)."""

    def __init__(self, inner: Controller) -> None:
        self.inner = inner
        self.infos: list[dict[str, Any]] = []

    def reset(self, seed: int | None = None) -> None:
        self.inner.reset(seed=seed)

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        self.infos.append(dict(info))
        return self.inner.act(observation, info)

    def low_level(self) -> LongitudinalController | None:
        return self.inner.low_level()


def _assert_fair(infos: list[dict[str, Any]]) -> None:
    for k, info in enumerate(infos):
        assert not set(info) & TRUTH_INFO_KEYS, (k, sorted(set(info) & TRUTH_INFO_KEYS))
        assert set(info) <= OBSERVABLE_INFO_KEYS, (k, sorted(set(info) - OBSERVABLE_INFO_KEYS))


def _step_info(seed: int = 0) -> dict[str, Any]:
    env = SleepCruiseEnv(WAKEFUL)
    env.reset(seed=seed)
    return env.step(np.array([5.0], dtype=np.float32))[4]


# ----------------------------------------------------------------------------- the allow-list
def test_observable_info_is_an_allow_list() -> None:
    info = {**_step_info(), "trip_seed": 7, "setting": 2, "a_future_key": 1.0,
            "peak_wrist_true_mps2_next": 3.0}
    before = dict(info)
    seen = observable_info(info)
    assert set(seen) == set(info) & OBSERVABLE_INFO_KEYS
    assert set(seen) == OBSERVABLE_INFO_KEYS - {"route_length_m"}  # a step reports the rest
    assert seen is not info and info == before  # a new dict; the env's info untouched
    seen["section"] = -1
    assert info["section"] == before["section"]
    assert list(seen) == [key for key in info if key in OBSERVABLE_INFO_KEYS]  # info's order


def test_every_key_the_env_reports_is_classified() -> None:
    """A key the env gains must be decided here (allowed, truth or excluded): it reaches no
    controller until it is added to the allow-list."""
    env = SleepCruiseEnv(WAKEFUL)
    _, reset_info = env.reset(seed=1)
    keys = set(reset_info)
    done = False
    while not done:
        *_, terminated, truncated, info = env.step(np.array([5.0], dtype=np.float32))
        keys |= set(info)
        done = terminated or truncated
    known = OBSERVABLE_INFO_KEYS | TRUTH_INFO_KEYS | OTHER_EXCLUDED_INFO_KEYS
    assert keys <= known, f"info keys {sorted(keys - known)}: classify them in observable.py"
    assert keys >= OBSERVABLE_INFO_KEYS, sorted(OBSERVABLE_INFO_KEYS - keys)  # none stale
    assert keys >= TRUTH_INFO_KEYS, sorted(TRUTH_INFO_KEYS - keys)


def test_controller_info_gives_the_full_info_only_to_a_clairvoyant_controller() -> None:
    info = _step_info()
    oracle = make("oracle:beam=2,levels=3")
    assert oracle.clairvoyant is True and controller_info(oracle, info) is info
    fair = make("actn:5")
    assert set(controller_info(fair, info)) == set(info) & OBSERVABLE_INFO_KEYS
    fair.clairvoyant = 1  # type: ignore[assignment]  (only True is clairvoyant)
    assert not set(controller_info(fair, info)) & TRUTH_INFO_KEYS


# ----------------------------------------------------------------------------- real trips
@pytest.mark.parametrize("spec", ["actn:5", "rand:discrete=false", "mpc-osqp:level=5"])
def test_no_truth_reaches_a_controller_over_real_trips(spec: str) -> None:
    spy = Spy(make(spec))
    env = sleepcruise.make(WAKEFUL)  # gymnasium's wrappers around the env
    for seed in (0, 1):
        spy.infos.clear()
        ep = run_episode(spy, env, seed=seed, max_sections=SECTIONS)
        assert ep.sections == SECTIONS == len(spy.infos)
        _assert_fair(spy.infos)
        # not vacuous: the spy got the reset info, then each driven section's observable info
        assert spy.infos[0]["eta_s"] > 0 and "trip_seed" not in spy.infos[0]
        for k, info in enumerate(spy.infos[1:]):
            assert info["section"] == k and "wrist_sample_age_s" in info and "state" in info
        # and the truth was there to leak: the full info has it, with wake-ups
        assert set(ep.info) >= TRUTH_INFO_KEYS and ep.info["wake_count"] > 0
        assert ep.record.sections["woke"].any()


def test_no_truth_reaches_a_controller_through_check_controller() -> None:
    spy = Spy(make("actn:5"))
    sleepcruise.check_controller(spy, config=WAKEFUL, observations=2, max_sections=2)
    assert len(spy.infos) > 3
    _assert_fair(spy.infos)
    assert any("wrist_sample_age_s" in info for info in spy.infos)


# ----------------------------------------------------------------------------- unchanged trips
def _drive_without_act(level: float, seed: int) -> tuple[float, pd.DataFrame, dict[str, Any]]:
    """The trip at a fixed level, stepped by hand: no controller, no info handed anywhere."""
    env = SleepCruiseEnv(WAKEFUL)
    env.reset(seed=seed)
    total = 0.0
    done = False
    while not done:
        _, reward, terminated, truncated, info = env.step(np.array([level], dtype=np.float32))
        total += float(reward)
        done = terminated or truncated
    return total, env.trip_record().sections, info


def _same_info(a: dict[str, Any], b: dict[str, Any]) -> None:
    assert list(a) == list(b)
    for key in a:
        if isinstance(a[key], np.ndarray):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key, strict=True)
        elif isinstance(a[key], float) and np.isnan(a[key]):
            assert np.isnan(b[key]), key
        else:
            assert a[key] == b[key], key


@pytest.mark.parametrize("seed", [0, 3])
def test_a_fixed_level_trip_is_bit_for_bit_unchanged(seed: int) -> None:
    total, sections, last_info = _drive_without_act(6.0, seed)
    assert len(sections) == SECTIONS
    for _ in range(2):
        ep = run_episode(make("actn:6"), SleepCruiseEnv(WAKEFUL), seed=seed)
        assert ep.total_reward == total  # bit for bit
        pd.testing.assert_frame_equal(
            ep.record.sections.drop(columns=TIMING_COLUMNS),
            sections.drop(columns=TIMING_COLUMNS), check_exact=True)
        # Episode.info stays the full info, truth included, the env's last info exactly
        assert set(ep.info) >= TRUTH_INFO_KEYS
        _same_info(ep.info, last_info)


# ----------------------------------------------------------------------------- the oracle
def test_the_oracle_still_gets_the_full_info() -> None:
    oracle = make("oracle:beam=2,levels=3")
    seen: list[dict[str, Any]] = []
    inner_act = oracle.act

    def act(observation: np.ndarray, info: dict[str, Any]) -> float:
        seen.append(dict(info))
        return inner_act(observation, info)

    oracle.act = act  # type: ignore[method-assign]  (this instance only)
    ep = run_episode(oracle, SleepCruiseEnv(WAKEFUL), seed=0, max_sections=SECTIONS)
    assert ep.sections == SECTIONS == len(seen)
    assert "trip_seed" in seen[0]  # the reset info, whole
    for info in seen[1:]:
        assert set(info) >= TRUTH_INFO_KEYS
    assert seen[-1]["wake_count"] > 0  # the wake count, truth, as the bound reads it
