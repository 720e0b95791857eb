"""The autopilot's low-level seat: the longitudinal controller called every control tick.

A real cruise controller knows its own state, the lead vehicle, the limits, curves and stop
lines ahead, and when it is due at the next checkpoints. :class:`LongitudinalContext`
carries exactly that; a :class:`LongitudinalController` turns it into an acceleration command
(m/s²), which the vehicle follows through its actuator lag. The command is held for the
controller's ``period_s``.

The built-in cruise autopilot runs compiled inside the simulation kernel (seat no controller,
or one with ``compiled = True``), so the per-tick loop never returns to Python for it. Any
other controller (the MPCs of ``controllers``) is called from Python once per ``period_s``
with a context built from the kernel's own perception (:func:`envs.kernel.perceive`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from envs.vehicle.profiles import AutopilotParams


@dataclass(frozen=True)
class LongitudinalContext:
    """What the ego's cruise controller knows at one control tick (SI units).

    Preview arrays cover the road from the ego's position up to the preview distance:
    ``limit_*`` are piecewise-constant speed bounds (posted limit × the level's speed factor
    and, separately, the curvature); ``stop_s_m`` are stop lines the ego must not pass now
    (red or yellow signals, stop signs not yet served, yields with cross traffic).
    """

    time_s: float
    position_m: float
    speed_mps: float
    accel_mps2: float
    lane: int
    level: float
    params: AutopilotParams
    lead_gap_m: float  # bumper-to-bumper gap; inf when no lead vehicle in preview
    lead_speed_mps: float
    lead_accel_mps2: float
    seg_start_m: np.ndarray  # preview segments (absolute route positions)
    seg_end_m: np.ndarray
    seg_limit_mps: np.ndarray  # posted limits
    seg_curvature_1pm: np.ndarray
    stop_s_m: np.ndarray  # stop lines ahead that currently require a stop
    checkpoint_s_m: np.ndarray  # next checkpoints (absolute positions)
    checkpoint_eta_s: np.ndarray  # their ETAs from trip start
    route_length_m: float
    wrist_mass_kg: float
    wrist_stiffness_npm: float
    wrist_damping_nspm: float
    #: the Kalman filter's wrist estimate [x̂_m, x̂dot_mps] per axis, shape (3, 2) — what the
    #: PPO agents see too; never the true wrist state
    wrist_state: np.ndarray
    actuator_lag_s: float
    wake_threshold_mps2: float
    standstill_gap_m: float  # the level's following distance
    #: the filter's wrist-IMU bias estimate b̂ per axis (m/s²), shape (3,)
    wrist_bias_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    #: the TRUE wrist [x_m, xdot_mps] per axis, shape (3, 2): only for a controller that asks
    #: for it (``wants_true_state``, an oracle); else ``None``
    wrist_state_true: np.ndarray | None = None
    #: age (s) of the last wrist sample the filter used: 0 without wearable faults; it grows
    #: through a dropout or a disconnect (envs.faults), and the estimate is then a prediction
    wrist_sample_age_s: float = 0.0


class ControllerGaveUp(RuntimeError):
    """Raised by a low-level controller that cannot go on (e.g. too many consecutive
    fallbacks): the backend ends the section and the env ends the episode with
    ``info["controller_failed"] = True``."""


@runtime_checkable
class LongitudinalController(Protocol):
    """Anything that sits in the autopilot's longitudinal seat."""

    #: seconds the command is held (a multiple of the physics tick)
    period_s: float
    #: True only for the built-in autopilot, which the kernel runs compiled
    compiled: bool
    #: optional attribute ``wants_true_state``: True asks the backend to add the true wrist
    #: state to the context (``wrist_state_true``; oracle controllers only)

    def reset(self, *, seed: int | None = None) -> None:
        """Start of a trip."""

    def command(self, ctx: LongitudinalContext) -> float:
        """Acceleration command in m/s² for the next ``period_s``."""
