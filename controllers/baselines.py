"""The paper's baselines: a fixed level (Actn8, Actn2, any level) and a uniform random level."""

from __future__ import annotations

from typing import Any

import numpy as np

from controllers.base import Controller
from envs.vehicle.profiles import LEVEL_MAX, LEVEL_MIN


class FixedLevel(Controller):
    """Always the same level (paper: Actn8 = level 8, Actn2 = level 2)."""

    def __init__(self, level: float) -> None:
        if not (LEVEL_MIN <= level <= LEVEL_MAX):
            raise ValueError(f"level = {level}: allowed {LEVEL_MIN}..{LEVEL_MAX}")
        self.level = float(level)

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        return self.level


class RandomLevel(Controller):
    """A level drawn uniformly at each checkpoint (paper: Rand).

    ``discrete=True`` draws from {0, …, 10} as the paper's action set; otherwise from [0, 10].
    The draws come from ``numpy.random.default_rng(seed)`` of the seed given to :meth:`reset`;
    the runner gives it :func:`envs.seeding.controller_seed` of (setting, trip seed, spec), so
    the sequence differs across settings, seeds and specs and repeats for the same three.
    """

    def __init__(self, discrete: bool = True, seed: int | None = None) -> None:
        self.discrete = discrete
        self._rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        if self.discrete:
            return float(self._rng.integers(int(LEVEL_MIN), int(LEVEL_MAX) + 1))
        return float(self._rng.uniform(LEVEL_MIN, LEVEL_MAX))
