"""The interface every controller implements.

At each route checkpoint a controller receives the observation (the last K state vectors,
paper eq. observation) and the env's ``info`` and returns an aggressiveness level in [0, 10].
A controller may also take the autopilot's low-level longitudinal seat
(:class:`envs.vehicle.longitudinal.LongitudinalController`), as the MPCs do.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from envs.config import ShieldConfig
from envs.vehicle.longitudinal import LongitudinalController


class Controller(ABC):
    """A high-level controller: observation → aggressiveness level."""

    #: the spec string that builds it, and its display label (set by the registry)
    spec: str = ""
    label: str = ""

    #: True for a controller that sees the future (:mod:`controllers.oracle`): a bound to
    #: measure regret against, never a controller a car could run
    clairvoyant: bool = False

    def bind_env(self, env: Any) -> None:
        """Called by the trip loop with the unwrapped env before each trip. Only clairvoyant
        controllers use it (to search the trip's future); others must ignore it."""

    def reset(self, seed: int | None = None) -> None:
        """Start of a trip; seed any randomness from ``seed``."""

    @abstractmethod
    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        """Level in [0, 10] for the next section."""

    def low_level(self) -> LongitudinalController | None:
        """A controller for the autopilot's longitudinal seat, or None for the autopilot's own."""
        return None

    def driving_config(self) -> Any | None:
        """What alone decides how this controller drives a trip, comparable with ``==`` (two
        controllers of one class with equal configs drive every trip alike), or None where it
        cannot say (the default: then only an identical spec counts as the same controller,
        :func:`controllers.registry.same_controller`)."""
        return None

    def shield(self) -> ShieldConfig | None:
        """The comfort shield this controller drives behind (:class:`envs.config.ShieldConfig`),
        or None for the env config's own ``shield`` (off by default); see
        :class:`controllers.shielded.Shielded`."""
        return None
