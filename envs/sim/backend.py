"""The backend interface and what a driven section returns.

:class:`SimulationBackend` is what the gymnasium env talks to, so an external traffic
simulator can drive the same env (:mod:`envs.sim.numba_backend` is the built-in one,
:mod:`envs.sim.sumo_backend` SUMO's). A section's result (:class:`SectionResult`) holds the
per-tick signals by name (:mod:`envs.schema`), the arrival time and the safety counters.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from envs import kernel as K
from envs.schema import SectionTicks
from envs.sim.scenario import Scenario
from envs.vehicle.longitudinal import LongitudinalController

#: A section's time wall (s after its start): ``sim.max_section_time_s`` plus this many times
#: the section's ETA, so that a long section still moving is never cut (docs/robustness.md,
#: "No silent cut-off").
WALL_ETA_FACTOR = 10.0
#: The deadlock detector: a section ends with ``end_reason = "deadlock"`` when the ego has not
#: advanced DEADLOCK_PROGRESS_M (m) within DEADLOCK_WINDOW_S (s) of simulated time.
DEADLOCK_WINDOW_S = 300.0
DEADLOCK_PROGRESS_M = 1.0


def section_wall_s(max_section_time_s: float, section_eta_s: float) -> float:
    """The time wall of a section (s from its start): ``max_section_time_s`` (s) plus
    :data:`WALL_ETA_FACTOR` times the section's ETA (s; a negative or NaN ETA counts 0)."""
    eta = section_eta_s if section_eta_s > 0.0 else 0.0
    return float(max_section_time_s + WALL_ETA_FACTOR * eta)


@dataclass
class SectionResult:
    """What happened in one section; ``ticks`` by name (envs.schema.KERNEL_TICK_FIELDS)."""

    index: int
    ticks: SectionTicks  # name → (n,) array
    ata_s: float  # interpolated crossing time of the section's end checkpoint
    reason: int  # kernel.STOP_*
    collisions: int
    aeb_events: int
    min_ttc_s: float
    #: collisions between two traffic vehicles in this section (count)
    traffic_collisions: int = 0
    decision_times_s: list[float] = field(default_factory=list)
    fallbacks: int = 0
    #: the low-level controller gave up (:class:`envs.vehicle.longitudinal.ControllerGaveUp`): the
    #: section ended there and the episode ends
    controller_failed: bool = False
    #: the comfort shield's decisions, interventions and infeasible decisions in the section
    shield_decisions: int = 0
    shield_interventions: int = 0
    shield_infeasible: int = 0

    @property
    def end_reason(self) -> str:
        """Why the section ended, by name: ``"controller_failed"`` if the low-level controller
        gave up, else :data:`envs.kernel.STOP_NAMES` of :attr:`reason` (``"checkpoint"``,
        ``"route_end"``, ``"deadlock"``, ``"time_wall"``)."""
        return "controller_failed" if self.controller_failed else K.STOP_NAMES[self.reason]

    @property
    def early_end(self) -> bool:
        """The section was cut before its checkpoint: a deadlock or its time wall."""
        return self.reason in (K.STOP_DEADLOCK, K.STOP_TIMEOUT) and not self.controller_failed


@dataclass
class BackendState:
    """A trip's simulation state between sections: the kernel's ego row and vehicle table,
    the random streams, the quarter-car, wrist and filter states (one row per axis), the section
    driven next and the wearable faults' buffer, state and stream."""

    ego: np.ndarray
    veh: np.ndarray
    rng: np.ndarray
    qc_x: np.ndarray
    w_x: np.ndarray
    kf_x: np.ndarray
    section: int
    fault_buf: np.ndarray = field(default_factory=lambda: np.zeros((1, 6)))
    fault_x: np.ndarray = field(default_factory=lambda: np.zeros(K.N_FAULT))
    fault_rng: np.ndarray = field(default_factory=lambda: np.ones(1, dtype=np.uint64))
    #: the comfort shield's corner wrist models [x, ẋ] (row 0 unused: the nominal model
    #: predicts from the Kalman estimate)
    shield_x: np.ndarray = field(default_factory=lambda: np.zeros((1, 2)))


@dataclass(frozen=True)
class BackendSnapshot:
    """A backend's state and the trip (scenario) it belongs to."""

    state: BackendState | None
    scenario: Scenario | None


@dataclass
class SectionStart:
    """What a section's driving starts from: the trip's ego row, the level's parameters, the
    stop position and time wall (``timeout_s``, absolute trip time, s), and the counters the
    section's result is measured from."""

    index: int
    ego: np.ndarray
    params: np.ndarray
    stop_s: float
    t_start_s: float
    s_start_m: float
    timeout_s: float
    collisions0: float
    aeb0: float
    traffic_collisions0: float
    fallbacks0: int
    #: the shield's counters at the start (decisions, interventions, infeasible)
    shield0: tuple[float, float, float] = (0.0, 0.0, 0.0)


class SimulationBackend(Protocol):
    """What the env needs from a simulator."""

    scenario: Scenario

    def reset(self, trip_seed: int) -> Scenario: ...

    def drive_section(
        self, level: float, low_level: LongitudinalController | None = None
    ) -> SectionResult: ...

    def snapshot(self) -> object: ...

    # optional: ``set_shield(shield: ShieldConfig | None)`` drives the next trips behind the
    # comfort shield (the built-in backends have it; the env refuses a shield without it)

    def restore(self, snapshot: object) -> None: ...
