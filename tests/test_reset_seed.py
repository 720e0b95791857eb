"""``env.reset``'s seed is checked by the project, not by gymnasium: a ConfigError naming the
seed, its value and the range [0, 2**63 - 1] (limits.SEED_MAX), for ``seed`` and for the
``trip_seed`` option alike."""

from __future__ import annotations

import numpy as np
import pytest

from envs import limits as L
from envs.config import ConfigError
from envs.gym.env import SleepCruiseEnv


@pytest.fixture(scope="module")
def env() -> SleepCruiseEnv:
    return SleepCruiseEnv(config={"route": {"length_m": 600.0}})


@pytest.mark.parametrize("seed", [-1, -(2**70), L.SEED_MAX + 1, 2**100, np.int64(-2), True,
                                  np.bool_(False), 1.5, 3.0, "3", [1]])
def test_a_seed_outside_the_range_or_not_an_integer_is_a_config_error(env, seed) -> None:
    with pytest.raises(ConfigError) as err:
        env.reset(seed=seed)
    msg = str(err.value)
    assert msg.startswith(f"seed (the trip seed) = {seed!r}: ") and len(msg.splitlines()) == 1
    assert f"[0, {L.SEED_MAX}]" in msg


def test_the_gymnasium_seed_and_the_trip_seed_option_are_named_apart(env) -> None:
    with pytest.raises(ConfigError, match=r"^seed = -1: allowed None or an integer in \[0, "):
        env.reset(seed=-1, options={"trip_seed": 3})
    with pytest.raises(ConfigError, match=r"^trip_seed = -3: allowed None or an integer in \[0, "):
        env.reset(seed=1, options={"trip_seed": -3})


@pytest.mark.parametrize("seed", [0, 7, np.int64(7), L.SEED_MAX])
def test_seeds_in_the_range_reset(env, seed) -> None:
    obs, info = env.reset(seed=seed)
    assert np.all(np.isfinite(obs)) and env._ep["trip_seed"] == int(seed)


def test_an_integer_seed_drives_the_same_trip_as_before(env) -> None:
    """The check only refuses: the same seed gives the same first step, numpy int or not."""
    env.reset(seed=7)
    a = env.step([5.0])
    env.reset(seed=np.int64(7))
    b = env.step([5.0])
    assert np.array_equal(a[0], b[0]) and a[1] == b[1]
