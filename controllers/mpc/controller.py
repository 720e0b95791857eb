"""The controller wrapper that puts an MPC in the autopilot's longitudinal seat.

:class:`MpcController` is a :class:`controllers.base.Controller`: ``act`` returns its
configured aggressiveness level (a higher-level policy may set :attr:`MpcController.level`
between checkpoints), and ``low_level`` returns the MPC the simulation calls every
``period_s``. The MPC reads the level in force from ``ctx.level`` and maps it to its cost
weights (:func:`controllers.mpc.options.weights_for_level`). The registry builds it from a
spec (:mod:`controllers.mpc.registration`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from controllers.base import Controller
from controllers.mpc.base import MpcBase
from controllers.mpc.options import check_level


class MpcController(Controller):
    """A fixed level on top, ``mpc`` in the longitudinal seat."""

    def __init__(self, mpc: MpcBase, level: float | None = None) -> None:
        self.mpc = mpc
        self._level = mpc.options.level if level is None else check_level(level)

    @property
    def label(self) -> str:
        """Display label; an oracle MPC's always says "(oracle)" (set by the registry)."""
        return getattr(self, "_label", "")

    @label.setter
    def label(self, value: str | None) -> None:
        text = value or ""
        if text and self.mpc.options.oracle and "oracle" not in text.lower():
            text = f"{text} (oracle)"
        self._label = text

    @property
    def level(self) -> float:
        """The level ``act`` returns (0 … 10)."""
        return self._level

    @level.setter
    def level(self, value: float) -> None:
        self._level = check_level(value)

    def reset(self, seed: int | None = None) -> None:
        self.mpc.reset(seed=seed)

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        return self._level

    def low_level(self) -> MpcBase:
        return self.mpc

    def driving_config(self) -> tuple[type, Any]:
        """The MPC's class and its options held at this controller's level
        (:meth:`controllers.mpc.options.MpcOptions.fixed_at`)."""
        return type(self.mpc), self.mpc.options.fixed_at(self._level)
