"""Training data regimes and the action mapping of the PPO agents.

Data regimes (which trip each training episode drives):

* ``"pool"`` — the paper's regime (§V-B): a fixed data set of ``pool_size`` = 100 trip
  sequences for the tested setting, one sampled at random per episode.
* ``"fresh"`` — a new trip every episode (the simulator can make as many as asked).

Both are a :class:`TripSeedWrapper`, which draws the episode's ``trip_seed`` from its own
seeded generator and passes it to the env as ``reset(options={"trip_seed": ...})``; the
generator's state can be saved and restored so that a resumed run continues the draw.

A pool may span several traffic settings (``settings``): its trips are then the pairs
(setting, trip seed) of :func:`trip_pairs`, one drawn per episode and passed on as
``reset(options={"setting": k, "trip_seed": s})`` (the env beneath must take a per-episode
setting: :class:`controllers.ppo.training_env.MultiSettingEnv`).

Action mapping: PPO's Gaussian policy works in a symmetric, normalised action space; the
:class:`LevelAction` wrapper exposes ``Box(-1, 1, (1,))`` and maps ``a`` to the level
``5 + 5·clip(a, −1, 1)`` ∈ [0, 10] (paper §III-B: a continuous aggressiveness level). An
untrained policy (mean ≈ 0) therefore starts near level 5, not at the clipped bound 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from envs.vehicle.profiles import LEVEL_MAX, LEVEL_MIN

DataRegime = Literal["fresh", "pool"]
DATA_REGIMES: tuple[str, ...] = ("fresh", "pool")

#: Tag mixed into the pool's seed so pool trips do not coincide with small evaluation seeds.
POOL_TAG = 0x5C_2025
#: Trip seeds are drawn from [0, TRIP_SEED_MAX).
TRIP_SEED_MAX = 2**31 - 1


def trip_pool(pool_size: int = 100, pool_seed: int = 0,
              exclude: Sequence[int] = ()) -> np.ndarray:
    """The ``pool_size`` distinct trip seeds of data pool ``pool_seed`` (int64, sorted).

    The pool depends only on (pool_size, pool_seed), not on the training seed: models trained
    with different seeds see the same data set, as in the paper. Seeds are drawn from
    [0, 2³¹−1), so the chance that one equals a small evaluation seed (0…9999) is ~1e-5 per
    pool; evaluation code can exclude them exactly with this function, or pass them as
    ``exclude`` (seeds never drawn into the pool; a pool that met none of them is unchanged).
    """
    if pool_size < 1:
        raise ValueError(f"pool_size = {pool_size}: must be >= 1")
    if pool_seed < 0:
        raise ValueError(f"pool_seed = {pool_seed}: must be >= 0")
    rng = np.random.default_rng([POOL_TAG, int(pool_seed)])
    banned = {int(s) for s in exclude}
    seeds: set[int] = set()
    while len(seeds) < pool_size:
        drawn = rng.integers(0, TRIP_SEED_MAX, pool_size - len(seeds))
        seeds.update(int(s) for s in drawn if int(s) not in banned)
    return np.array(sorted(seeds), dtype=np.int64)


def trip_pairs(settings: Sequence[int], seeds: Sequence[int]) -> np.ndarray:
    """Every (setting, trip seed) of ``settings`` × ``seeds``: an (n, 2) int64 array, setting
    major (the trips of a multi-setting pool)."""
    if len(settings) == 0 or len(seeds) == 0:
        raise ValueError("a multi-setting pool needs at least one setting and one trip seed")
    return np.array([(int(k), int(s)) for k in settings for s in seeds], dtype=np.int64)


class TripSeedWrapper(gym.Wrapper):
    """Chooses each episode's trip: from a fixed pool (``"pool"``) or a new one (``"fresh"``).

    ``reset(seed=s)`` reseeds the draw (stable-baselines3 does this once, with seed + env
    index); an explicit ``options["trip_seed"]`` is passed through unchanged (evaluation).
    The trip of the current episode is in ``info["trip_seed"]`` (the env reports it).

    With ``settings``, each episode also draws its setting: the pool is then
    :func:`trip_pairs` (``settings`` × ``pool``), one pair per episode; the fresh regime draws
    a setting uniformly, then a new trip seed. Without ``settings`` the draw is as before.
    """

    def __init__(self, env: gym.Env, regime: DataRegime = "fresh",
                 pool: np.ndarray | None = None, seed: int = 0,
                 settings: Sequence[int] | None = None) -> None:
        super().__init__(env)
        if regime not in DATA_REGIMES:
            raise ValueError(f"data_regime = {regime!r}: allowed {DATA_REGIMES}")
        if regime == "pool" and (pool is None or len(pool) == 0):
            raise ValueError("data_regime = 'pool' needs a non-empty pool of trip seeds")
        if settings is not None and len(settings) == 0:
            raise ValueError("settings: must be None or a non-empty list of setting indices")
        self.regime = regime
        self.pool = None if pool is None else np.asarray(pool, dtype=np.int64)
        self.settings = None if settings is None else tuple(int(k) for k in settings)
        self.pairs = (trip_pairs(self.settings, self.pool)
                      if self.settings is not None and self.pool is not None else None)
        self._rng = np.random.default_rng([POOL_TAG, 1, int(seed)])

    def draw_trip_seed(self) -> int:
        """The next episode's trip seed (advances the generator)."""
        if self.regime == "pool":
            assert self.pool is not None
            return int(self.pool[self._rng.integers(len(self.pool))])
        return int(self._rng.integers(0, TRIP_SEED_MAX))

    def draw_trip(self) -> tuple[int | None, int]:
        """The next episode's (setting, trip seed); setting None without ``settings``."""
        if self.settings is None:
            return None, self.draw_trip_seed()
        if self.regime == "pool":
            assert self.pairs is not None
            k, s = self.pairs[self._rng.integers(len(self.pairs))]
            return int(k), int(s)
        k = self.settings[int(self._rng.integers(len(self.settings)))]
        return k, int(self._rng.integers(0, TRIP_SEED_MAX))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._rng = np.random.default_rng([POOL_TAG, 1, int(seed)])
        opts = dict(options or {})
        if "trip_seed" not in opts:
            setting, opts["trip_seed"] = self.draw_trip()
            if setting is not None:
                opts.setdefault("setting", setting)
        return self.env.reset(seed=seed, options=opts)

    def rng_state(self) -> dict[str, Any]:
        """The draw's generator state (JSON-serialisable), for checkpoints."""
        return self._rng.bit_generator.state

    def set_rng_state(self, state: dict[str, Any]) -> None:
        """Restore a state returned by :meth:`rng_state`."""
        self._rng.bit_generator.state = state


def level_from_action(action: np.ndarray | float) -> float:
    """Level in [0, 10] from a normalised action a: ``5 + 5·clip(a, −1, 1)``."""
    a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
    half = 0.5 * (LEVEL_MAX - LEVEL_MIN)
    return float(np.clip(LEVEL_MIN + half * (a + 1.0), LEVEL_MIN, LEVEL_MAX))


class LevelAction(gym.ActionWrapper):
    """Exposes ``Box(-1, 1, (1,))`` to the agent and drives the level ``5 + 5·clip(a, −1, 1)``."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError(f"LevelAction needs a continuous level (Box), got {env.action_space}")
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def action(self, action: np.ndarray) -> np.ndarray:
        return np.array([level_from_action(action)], dtype=np.float32)
