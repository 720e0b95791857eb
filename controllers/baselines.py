"""The paper's baselines: a fixed level (Actn8, Actn2, any level) and a uniform random level.

Their spec factories (``actn:LEVEL``, ``rand:discrete=…``; rows of
:data:`controllers.families.BUILTINS`) are :func:`make_fixed_level` and
:func:`make_random_level`.
"""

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


def _float(value: str, what: str, lo: float, hi: float) -> float:
    try:
        x = float(value)
    except ValueError:
        raise ValueError(f"{what} = {value!r}: must be a number in [{lo}, {hi}]") from None
    if not lo <= x <= hi:
        raise ValueError(f"{what} = {x}: allowed [{lo}, {hi}]")
    return x


def make_fixed_level(arg: str | None, opts: dict[str, str]) -> Controller:
    """``actn:LEVEL`` or ``actn:level=LEVEL`` → :class:`FixedLevel` (any level 0..10)."""
    if arg is None and set(opts) - {"level"}:
        raise ValueError(f"actn: unknown options {sorted(set(opts) - {'level'})}; use actn:LEVEL")
    value = arg if arg is not None else opts.get("level")
    if value is None:
        raise ValueError("actn needs a level: actn:8 (any level 0..10)")
    return FixedLevel(_float(value, "actn level", 0.0, 10.0))


def make_random_level(arg: str | None, opts: dict[str, str]) -> Controller:
    """``rand`` or ``rand:discrete=true|false`` → :class:`RandomLevel`."""
    bad = set(opts) - {"discrete"}
    if arg is not None or bad:
        raise ValueError(
            f"rand: unknown options {sorted(bad) or arg!r}; allowed: discrete=true|false"
        )
    discrete = opts.get("discrete", "true").lower()
    if discrete not in ("true", "false"):
        raise ValueError(f"rand discrete = {discrete!r}: allowed true|false")
    return RandomLevel(discrete=discrete == "true")
