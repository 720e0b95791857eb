"""The clairvoyant bound (controllers/oracle.py) against exhaustive search and the baselines."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from controllers.episode import run_episode
from controllers.oracle import ClairvoyantOracle, OracleOptions, clairvoyant_bound
from controllers.registry import make
from envs.gym.env import SleepCruiseEnv
from envs.gym.reward import DEFAULT_WAKE_PENALTY, late_rate, objective_return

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


# ---- the whole-route objective -------------------------------------------------------------

WHOLE = {"route": {"length_m": 1800.0}, "sleep": {"on_wake": "continue"}}


def _whole_route(sections, wake_penalty: float) -> float:
    return objective_return(sections["reward"], sections["woke"], "whole_route", wake_penalty)


@pytest.mark.parametrize(("seed", "wake_penalty"), [(1, 0.1), (4, DEFAULT_WAKE_PENALTY)])
def test_whole_route_bound_dominates_every_fixed_level(seed: int, wake_penalty: float) -> None:
    oracle = make(f"oracle:objective=whole_route,wake_penalty={wake_penalty}")
    ep = run_episode(oracle, SleepCruiseEnv(config=WHOLE), seed=seed)
    bound = oracle.bound
    assert bound.objective == "whole_route"
    assert len(bound.levels) == len(ep.record.sections) == 6  # the whole route, wakes or not
    # the replay earns the bound's whole-route return exactly, as the evaluation scores it
    assert _whole_route(ep.record.sections, wake_penalty) == bound.objective_return
    woken = []
    for k in range(11):
        other = run_episode(make(f"actn:{k}"), SleepCruiseEnv(config=WHOLE), seed=seed)
        fixed = _whole_route(other.record.sections, wake_penalty)
        assert fixed <= bound.objective_return + 1e-12, (k, fixed, bound.objective_return)
        woken.append(bool(other.record.sections["woke"].any()))
    # not a vacuous check: the fast levels wake the infant, so a wake-up is weighed
    assert any(woken) and not all(woken)


def test_whole_route_and_paper_bounds_differ_where_a_wake_up_pays_under_the_paper() -> None:
    """Under the paper's return a wake-up in the last section costs nothing; under the
    whole route it costs λ: the two bounds rank the same trip differently."""
    env = SleepCruiseEnv(config=WHOLE)
    env.reset(seed=1)
    paper = clairvoyant_bound(env, OracleOptions(objective="paper", beam=4, levels=6))
    env.reset(seed=1)
    whole = clairvoyant_bound(env, OracleOptions(objective="whole_route", beam=4, levels=6,
                                                 wake_penalty=5.0))
    assert paper.objective == "reward" and paper.objective_return == paper.episode_return
    assert whole.wake_sections == 0 < paper.wake_sections
    assert whole.objective_return == pytest.approx(whole.episode_return, abs=1e-12)


def test_whole_route_refuses_an_env_that_ends_at_a_wake_up() -> None:
    env = SleepCruiseEnv(config={"route": {"length_m": 900.0}})  # on_wake terminate
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"on_wake = 'terminate'.*'continue'"):
        clairvoyant_bound(env, OracleOptions(objective="whole_route"))
    with pytest.raises(ValueError, match="on_wake"):
        run_episode(make("oracle:objective=whole_route"),
                    SleepCruiseEnv(config={"route": {"length_m": 900.0}}), seed=0)


def test_options_of_the_objectives() -> None:
    assert make("oracle:objective=paper").options.objective == "reward"
    opts = make("oracle:objective=whole_route,wake_penalty=0.25").options
    assert (opts.objective, opts.wake_penalty) == ("whole_route", 0.25)
    assert make("oracle:wake_penalty=2").options.wake_penalty == 2.0
    assert OracleOptions().wake_penalty == DEFAULT_WAKE_PENALTY
    with pytest.raises(ValueError, match=r"wake_penalty = 'cheap': must be a number >= 0"):
        make("oracle:wake_penalty=cheap")
    with pytest.raises(ValueError, match=r"wake_penalty = -1\.0: .*greater than or equal to 0"):
        make("oracle:wake_penalty=-1")
    with pytest.raises(ValueError, match=r"wake_penalty = nan: .*finite"):
        make("oracle:wake_penalty=nan")
    with pytest.raises(ValueError, match=r"objective = 'fast'.*whole_route; paper is an alias"):
        make("oracle:objective=fast")
    with pytest.raises(ValueError, match=r"beam = '2\.5': must be an integer"):
        make("oracle:beam=2.5")


def test_a_recorded_trip_searches_without_tick_records_and_keeps_its_own() -> None:
    """The evaluation records every tick; the search must not copy them into each of its
    thousands of snapshots (it ran out of memory doing so), yet find the same bound and leave
    the trip's own record whole."""
    cfg = {"route": {"length_m": 1500.0}, "sleep": {"on_wake": "continue"}}
    plain = run_episode(ClairvoyantOracle(OracleOptions(beam=3)), SleepCruiseEnv(config=cfg),
                        seed=5)
    oracle = ClairvoyantOracle(OracleOptions(beam=3))
    env = SleepCruiseEnv(config={**cfg, "record_ticks": True})
    sizes: list[int] = []
    snapshot = env.snapshot

    def counting_snapshot():  # every snapshot the search takes, with its tick count
        snap = snapshot()
        sizes.append(len((snap["env"] or {}).get("ticks", [])))
        return snap

    env.snapshot = counting_snapshot  # type: ignore[method-assign]
    recorded = run_episode(oracle, env, seed=5)
    assert list(recorded.record.sections["level"]) == list(plain.record.sections["level"])
    assert recorded.record.sections.equals(plain.record.sections)
    assert len(sizes) > 10 and max(sizes[1:]) == 0  # only the trip's own snapshot has ticks
    ticks = recorded.record.ticks
    assert ticks is not None and len(ticks["time_s"]) > 0
    assert float(np.max(ticks["time_s"])) == pytest.approx(
        float(recorded.record.sections["ata_s"].iloc[-1]), abs=0.02)
