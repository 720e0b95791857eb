"""The gymnasium env: API conformance, determinism, snapshots, errors."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs  # noqa: F401  (registers SleepCruise-v0)
from envs.config import ConfigError
from envs.gym.env import SleepCruiseEnv

SHORT = {"route": {"length_m": 1200.0, "checkpoint_spacing_m": 300.0}}


def drive(env, levels, seed):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    rewards = []
    for lvl in levels:
        obs, r, term, trunc, info = env.step(np.array([lvl], dtype=np.float32))
        out.append(obs)
        rewards.append(r)
        if term or trunc:
            break
    return np.array(out), np.array(rewards)


@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
def test_check_env_passes(action_type):
    env = gym.make("SleepCruise-v0", config=SHORT, action_type=action_type)
    check_env(env.unwrapped, skip_render_check=True)


def test_make_with_keywords_and_spaces():
    env = gym.make("SleepCruise-v0", config=SHORT, history_length=3)
    assert env.observation_space.shape == (3, 14)
    assert env.action_space.shape == (1,)
    obs, info = env.reset(seed=1)
    assert obs.shape == (3, 14) and obs.dtype == np.float32
    assert not obs.any(), "the history is zero-padded at the start"
    assert info["n_sections"] == 4


def test_same_seed_same_trip_bit_for_bit():
    a = SleepCruiseEnv(SHORT)
    b = SleepCruiseEnv(SHORT)
    levels = [3, 7, 1, 9]
    oa, ra = drive(a, levels, seed=11)
    # something else runs in between, in the same process
    drive(SleepCruiseEnv(SHORT), [5, 5], seed=99)
    ob, rb = drive(b, levels, seed=11)
    np.testing.assert_array_equal(oa, ob)
    np.testing.assert_array_equal(ra, rb)


def test_different_seeds_differ():
    e = SleepCruiseEnv(SHORT)
    o1, _ = drive(e, [1, 1, 1, 1], seed=1)
    o2, _ = drive(e, [1, 1, 1, 1], seed=2)
    assert not np.array_equal(o1, o2)


def test_snapshot_restore_reproduces_branch():
    e = SleepCruiseEnv(SHORT, record_ticks=True)
    e.reset(seed=5)
    e.step([1.0])
    snap = e.snapshot()
    first = [e.step([2.0])[:2] for _ in range(2)]
    e.restore(snap)
    second = [e.step([2.0])[:2] for _ in range(2)]
    for (o1, r1), (o2, r2) in zip(first, second, strict=True):
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2
    # a different branch from the same snapshot gives a different section
    e.restore(snap)
    o3, _, *_ = e.step([9.0])
    assert not np.array_equal(o3, first[0][0])


def test_nan_action_refused_with_clear_error():
    e = SleepCruiseEnv(SHORT)
    e.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        e.step(np.array([np.nan], dtype=np.float32))


def test_out_of_range_action_clipped_and_reported():
    e = SleepCruiseEnv(SHORT)
    e.reset(seed=0)
    _, _, _, _, info = e.step(np.array([14.0], dtype=np.float32))
    assert info["action_clipped"] and info["level"] == 10.0 and info["level_requested"] == 14.0
    e.reset(seed=0)
    _, _, _, _, info = e.step(np.array([4.0], dtype=np.float32))
    assert not info["action_clipped"]


def test_discrete_action_space_refuses_fraction():
    e = SleepCruiseEnv(SHORT, action_type="discrete")
    e.reset(seed=0)
    with pytest.raises(ValueError, match="integers 0..10"):
        e.step(3.5)


@pytest.mark.parametrize(
    "override, fragment",
    [
        ({"traffic": {"density_veh_per_km": -1}}, "traffic.density_veh_per_km = -1"),
        ({"wrist": {"mass_kg": 0}}, "wrist.mass_kg = 0"),
        ({"sleep": {"signal": "dream"}}, "sleep.signal = 'dream'"),
        ({"route": {"lenght_m": 10}}, "route.lenght_m = 10: unknown field"),
        ({"sim": {"dt_s": 1.0}}, "sim.dt_s = 1.0"),
    ],
)
def test_bad_config_names_field_value_and_range(override, fragment):
    with pytest.raises(ConfigError) as err:
        gym.make("SleepCruise-v0", config=override)
    assert fragment in str(err.value)


def test_unknown_profile_lists_available():
    with pytest.raises(ValueError, match=r"autopilot.profile = 'nope'.*available"):
        SleepCruiseEnv(SHORT, autopilot={"profile": "nope"})


def test_episode_ends_and_step_after_end_refused():
    e = SleepCruiseEnv(SHORT, sleep={"threshold_mps2": 50.0})
    e.reset(seed=3)
    done = False
    n = 0
    while not done:
        _, _, term, trunc, _ = e.step([5.0])
        done = term or trunc
        n += 1
    assert trunc and not term and n == 4
    with pytest.raises(RuntimeError, match="reset"):
        e.step([5.0])


def test_wake_up_terminates():
    # a hair-trigger infant wakes in the first section
    e = SleepCruiseEnv(SHORT, sleep={"threshold_mps2": 0.05})
    e.reset(seed=3)
    _, _, term, trunc, info = e.step([5.0])
    assert term and not trunc and info["woke"]
    rec = e.trip_record()
    assert bool(rec.sections["woke"].iloc[-1]) and rec.sections["wake_time_s"].notna().iloc[-1]
