"""Wearable and car-IMU faults as settings (docs/robustness.md#wearable-faults).

The paper leaves sensor latency as future work. :class:`FaultsConfig` (``faults`` in the
env config) sets what can go wrong between the infant's wrist and the Kalman filter, all off
by default (and then the trip is bit for bit the fault-free one):

* **dropout**: bursts of lost wrist samples start as a Poisson process
  (``dropout_rate_hz``), each lasting ``dropout_burst_s``;
* **latency** of the wrist IMU stream (``wrist_latency_s``, 0–500 ms) and of the car's own
  IMU (``car_latency_s``): the filter receives samples that old;
* **bias drift**: the wrist IMU's bias walks randomly (``bias_drift_mps2_per_sqrt_s``) on top
  of its per-trip constant bias;
* **saturation**: each wrist-IMU axis reads at most ± ``saturation_mps2``;
* **disconnect**: no wrist samples at all from ``disconnect_start_s`` for
  ``disconnect_duration_s`` (trip time);
* **model mismatch** (``wrist_param_spread``): the infant's true wrist mass, stiffness and
  damping are drawn per trip around the nominal values the filter is designed with.

Through a gap the filter predicts from the car IMU alone and the age of the last wrist sample
it used grows (the per-tick column ``wrist_sample_age_s``); an estimate older than
``stale_after_s`` is stale (:func:`stale`). Every draw comes from the trip's own fault stream
(seeded from the trip seed).

**One table.** :class:`FaultsConfig`'s fields are the table of fault settings: each field the
compiled loop reads carries a :class:`KernelSetting` in its annotation (its kernel global's
name, how the value converts, whether it switches the fault path on, the state columns it
keeps). From it follow :attr:`FaultsConfig.active`, :func:`kernel_globals`,
:data:`KERNEL_GLOBAL_FIELDS` (the fault entries of ``envs.kernel.GLOBAL_FIELDS``) and
:data:`KERNEL_STATE_FIELDS` (those of ``envs.kernel.FAULT_FIELDS``).

Adding a wearable fault:

1. here, one field of :class:`FaultsConfig` (per setting) with its ``Field`` (default: off,
   bounds, description) and a ``KernelSetting("fault_<name>", converter, switch=True,
   state=(...))`` in its ``Annotated`` type (converters: ``_as_is``, ``_in_ticks``,
   ``_at_least_a_tick``, … or a new one of (value, config, dt_s));
2. in ``envs/kernel/sensing.py``, one ``@njit(cache=True, _nrt=False)`` function reading
   ``g.fault_<name>`` (and its state, ``fault_x[FAULT["<column>"]]``), called from
   :func:`envs.kernel.sensing.wrist_sample_lost` if it loses wrist samples, or where
   :func:`envs.kernel.sensing.wrist_fault_tick` forms the wrist IMU reading if it distorts it.

Nothing else changes: the kernel's globals record, its fault state, the backend's globals and
numba's cache (keyed on this file too, ``envs.kernel.cache``) follow.

This module sits below :mod:`envs.config` (which imports it), so it imports nothing of envs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


@dataclass(frozen=True)
class KernelSetting:
    """How one :class:`FaultsConfig` field reaches the compiled loop (its row's kernel half).

    ``global_name`` is its entry in the kernel's globals (``envs.kernel.GLOBAL_FIELDS``), set
    to ``value(field value, config, dt_s)``; ``switch``: a value other than the field's default
    turns the kernel's fault path on (:attr:`FaultsConfig.active`); ``state``: the fault state
    columns it keeps between ticks (``envs.kernel.FAULT_FIELDS``, all starting at 0).
    """

    global_name: str
    value: Callable[[Any, FaultsConfig, float], float]
    switch: bool = False
    state: tuple[str, ...] = ()


def _as_is(value: float, cfg: FaultsConfig, dt_s: float) -> float:
    """The value itself."""
    return value


def _in_ticks(value: float, cfg: FaultsConfig, dt_s: float) -> float:
    """A latency (s) in whole ticks (:func:`latency_ticks`)."""
    return float(latency_ticks(value, dt_s))


def _at_least_a_tick(value: float, cfg: FaultsConfig, dt_s: float) -> float:
    """A duration (s), at least one tick."""
    return max(value, dt_s)


def _range_or_unlimited(value: float | None, cfg: FaultsConfig, dt_s: float) -> float:
    """A range (m/s²); None (unlimited) as 1e9."""
    return 1.0e9 if value is None else value


def _disconnect_end(value: float, cfg: FaultsConfig, dt_s: float) -> float:
    """The disconnect's end (trip time, s) from its duration; −1 when it never happens."""
    end = cfg.disconnect_start_s + value
    return end if value > 0.0 else -1.0


class FaultsConfig(BaseModel):
    """Wearable and car-IMU faults (all off by default). Times in s, accelerations in m/s²."""

    model_config = ConfigDict(
        extra="forbid", frozen=True, validate_default=True, strict=True, allow_inf_nan=False
    )

    dropout_rate_hz: Annotated[
        float,
        KernelSetting("fault_dropout_rate_hz", _as_is, switch=True, state=("dropout_until_s",)),
    ] = Field(0.0, ge=0.0, le=10.0, description="dropout bursts per second of trip (Poisson)")
    dropout_burst_s: Annotated[
        float, KernelSetting("fault_dropout_burst_s", _at_least_a_tick)
    ] = Field(
        0.0, ge=0.0, le=60.0, description="length of each dropout burst (at least one tick)"
    )
    wrist_latency_s: Annotated[
        float, KernelSetting("fault_wrist_latency_ticks", _in_ticks, switch=True)
    ] = Field(0.0, ge=0.0, le=0.5, description="wrist IMU stream delay")
    car_latency_s: Annotated[
        float, KernelSetting("fault_car_latency_ticks", _in_ticks, switch=True)
    ] = Field(0.0, ge=0.0, le=0.5, description="car IMU delay")
    bias_drift_mps2_per_sqrt_s: Annotated[
        float,
        KernelSetting(
            "fault_bias_drift_mps2_per_sqrt_s",
            _as_is,
            switch=True,
            state=("bias_drift_x_mps2", "bias_drift_y_mps2", "bias_drift_z_mps2"),
        ),
    ] = Field(0.0, ge=0.0, le=1.0, description="random walk of the wrist IMU bias per axis")
    saturation_mps2: Annotated[
        float | None, KernelSetting("fault_saturation_mps2", _range_or_unlimited, switch=True)
    ] = Field(None, gt=0.0, le=500.0, description="wrist IMU range per axis (None: unlimited)")
    disconnect_start_s: Annotated[
        float, KernelSetting("fault_disconnect_start_s", _as_is)
    ] = Field(0.0, ge=0.0, le=86_400.0, description="wearable disconnected from (trip time)")
    disconnect_duration_s: Annotated[
        float, KernelSetting("fault_disconnect_end_s", _disconnect_end, switch=True)
    ] = Field(
        0.0, ge=0.0, le=86_400.0, description="for this long (0: never disconnected)"
    )
    # not the kernel's: drawn per trip in Python (draw_wrist_params) and read by the backend
    wrist_param_spread: float = Field(
        0.0,
        ge=0.0,
        le=0.5,
        description="per trip, the true wrist's m, k, c are the nominal ones (the filter's) "
        "× exp(N(0, spread²)) each; 0: nominal",
    )
    stale_after_s: float = Field(
        0.5, gt=0.0, le=60.0, description="an estimate whose last wrist sample is older is stale"
    )

    @property
    def active(self) -> bool:
        """True when any switch setting differs from its default (the kernel then runs its
        fault path)."""
        return any(
            getattr(self, name) != type(self).model_fields[name].default
            for name, setting in KERNEL_SETTINGS.items()
            if setting.switch
        )


def _kernel_settings() -> dict[str, KernelSetting]:
    out = {}
    for name, info in FaultsConfig.model_fields.items():
        for meta in info.metadata:
            if isinstance(meta, KernelSetting):
                out[name] = meta
    return out


#: FaultsConfig field name → its :class:`KernelSetting`, in field order (a field without one
#: is not the kernel's).
KERNEL_SETTINGS: dict[str, KernelSetting] = _kernel_settings()

#: The kernel globals the fault settings fill (``envs.kernel.GLOBAL_FIELDS`` holds them after
#: ``faults_on``), in field order.
KERNEL_GLOBAL_FIELDS: tuple[str, ...] = tuple(s.global_name for s in KERNEL_SETTINGS.values())

#: The fault state columns the settings keep (``envs.kernel.FAULT_FIELDS`` after the wrist
#: sample's age), in field order.
KERNEL_STATE_FIELDS: tuple[str, ...] = tuple(
    column for s in KERNEL_SETTINGS.values() for column in s.state
)


def draw_wrist_params(
    mass_kg: float, stiffness_npm: float, damping_nspm: float, spread: float,
    rng: np.random.Generator,
) -> tuple[float, float, float]:
    """The trip's true wrist (m kg, k N/m, c N·s/m): each nominal value × exp(N(0, spread²))."""
    f = np.exp(rng.normal(0.0, spread, 3))
    return float(mass_kg * f[0]), float(stiffness_npm * f[1]), float(damping_nspm * f[2])


def latency_ticks(latency_s: float, dt_s: float) -> int:
    """A latency (s) in whole ticks of ``dt_s`` (s), rounded to the nearest."""
    return int(math.floor(latency_s / dt_s + 0.5))


def buffer_length(cfg: FaultsConfig, dt_s: float) -> int:
    """Rows of the delay line that holds the latest wrist and car IMU samples."""
    return max(latency_ticks(cfg.wrist_latency_s, dt_s), latency_ticks(cfg.car_latency_s, dt_s)) + 1


def kernel_globals(cfg: FaultsConfig, dt_s: float) -> dict[str, float]:
    """The fault settings as the kernel's globals (``envs.kernel.GLOBAL_FIELDS``)."""
    values = {"faults_on": 1.0 if cfg.active else 0.0}
    for name, setting in KERNEL_SETTINGS.items():
        values[setting.global_name] = setting.value(getattr(cfg, name), cfg, dt_s)
    return values


def stale(age_s: np.ndarray, cfg: FaultsConfig) -> np.ndarray:
    """Per tick: True where the estimate's last wrist sample is older than ``stale_after_s``."""
    return np.asarray(age_s) > cfg.stale_after_s
