"""The clairvoyant bound (controllers/oracle.py) against exhaustive search and the baselines."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from controllers.episode import run_episode
from controllers.oracle import ClairvoyantOracle, OracleOptions, clairvoyant_bound
from controllers.registry import make
from envs.gym.env import SleepCruiseEnv
from envs.gym.reward import late_rate

#: a 3-section trip (900 m, checkpoints every 300 m)
THREE = {"route": {"length_m": 900.0}}
LEVELS = [float(k) for k in range(11)]


def _drive(env: SleepCruiseEnv, seed: int, levels) -> tuple[float, float, int]:
    """(paper return, whole-route late rate, waking sections) of a level sequence, driven from
    a fresh reset (no snapshots: an independent check of the search)."""
    _, info = env.reset(seed=seed)
    total, wakes = 0.0, 0
    for level in levels:
        _, r, term, trunc, info = env.step(np.array([level], dtype=np.float32))
        if wakes == 0:
            total += r
        wakes = info["wake_count"]
        if term or trunc:
            break
    return total, late_rate(info["eta_s"], info["ata_s"]), wakes


@pytest.fixture(scope="module")
def exhaustive() -> dict[tuple[float, ...], tuple[float, float, int]]:
    env = SleepCruiseEnv(config=THREE)
    return {seq: _drive(env, 3, seq) for seq in itertools.product(LEVELS, repeat=3)}


def test_bound_equals_exhaustive_optimum(exhaustive) -> None:
    env = SleepCruiseEnv(config=THREE)
    env.reset(seed=3)
    bound = clairvoyant_bound(env, OracleOptions(refine=0))  # the beam on the grid alone
    best = max(v[0] for v in exhaustive.values())
    assert bound.episode_return == pytest.approx(best, abs=1e-12)
    assert exhaustive[tuple(bound.levels) + (10.0,) * (3 - len(bound.levels))][0] == (
        pytest.approx(best, abs=1e-12)
    )
    # the default's local search between grid levels can only improve on the grid optimum
    env.reset(seed=3)
    refined = clairvoyant_bound(env, OracleOptions())
    assert refined.episode_return >= best - 1e-12
    assert _drive(env, 3, refined.levels)[0] == pytest.approx(refined.episode_return, abs=1e-12)


def test_late_bound_equals_exhaustive_least_late_without_wake(exhaustive) -> None:
    env = SleepCruiseEnv(config={**THREE, "sleep": {"on_wake": "continue"}})
    env.reset(seed=3)
    bound = clairvoyant_bound(env, OracleOptions(objective="late", refine=0))
    # the exhaustive table terminates at a wake: a sequence without wake-ups is the same trip
    calm = [v[1] for v in exhaustive.values() if v[2] == 0]
    assert calm, "some sequence must keep the infant asleep"
    assert bound.wake_sections == 0
    assert bound.late_rate == pytest.approx(min(calm), abs=1e-12)


@pytest.mark.parametrize("seed", [0, 7])
def test_no_fixed_level_or_rand_beats_the_bound(seed: int) -> None:
    cfg = {"route": {"length_m": 2400.0}}
    env = SleepCruiseEnv(config=cfg)
    oracle = make("oracle")
    ep = run_episode(oracle, env, seed=seed)
    bound = oracle.bound
    assert bound is not None
    for spec in [f"actn:{k}" for k in range(11)] + ["rand"]:
        other = run_episode(make(spec), SleepCruiseEnv(config=cfg), seed=seed)
        assert other.total_reward <= bound.episode_return + 1e-12, spec
    # the replay reaches the bound exactly: the trip loop's return is the search's
    assert ep.total_reward == pytest.approx(bound.episode_return, abs=1e-12)


def test_replay_is_bit_for_bit() -> None:
    cfg = {"route": {"length_m": 1500.0}, "sleep": {"on_wake": "continue"}}
    oracle = ClairvoyantOracle(OracleOptions(beam=4))
    a = run_episode(oracle, SleepCruiseEnv(config=cfg), seed=11)
    levels = oracle.bound.levels
    env = SleepCruiseEnv(config=cfg)
    env.reset(seed=11)
    for lv in levels:
        env.step(np.array([lv], dtype=np.float32))
    b_sections = env.trip_record().sections
    assert list(a.record.sections["level"]) == list(levels)
    assert a.record.sections.equals(b_sections)
    again = run_episode(oracle, SleepCruiseEnv(config=cfg), seed=11)
    assert again.record.sections.equals(a.record.sections)


def test_bad_options_are_one_clear_line() -> None:
    with pytest.raises(ValueError, match="beam"):
        make("oracle:beam=0")
    with pytest.raises(ValueError, match="unknown"):
        make("oracle:width=3")
    with pytest.raises(ValueError, match="objective"):
        make("oracle:objective=fast")
