"""Names of the simulation's per-tick signals, defined once (units in the names).

:data:`KERNEL_TICK_FIELDS` are the columns the compiled loop (:mod:`envs.kernel`) writes each
tick, in column order: the kernel's ``O_*`` indices are derived from this tuple.
:data:`ENV_TICK_FIELDS` are added per tick by the env. A trip record's per-tick arrays
(:data:`TICK_FIELDS`, :mod:`envs.gym.record`) are the kernel columns not in
:data:`UNRECORDED_TICK_FIELDS`, then the env's.

A backend hands a section's ticks over as :class:`SectionTicks`, keyed by these names, so
nothing outside the kernel and its backend indexes kernel columns.

Numba's on-disk cache of :mod:`envs.kernel` is keyed on this module too
(:mod:`envs.kernel.cache`): after changing a tuple here the kernel recompiles by itself.
"""

from __future__ import annotations

import numpy as np

#: Columns written by the compiled loop, in column order.
KERNEL_TICK_FIELDS = (
    "time_s",  # trip time at the end of the tick
    "position_m",  # arc length along the route
    "speed_mps",
    "accel_long_mps2",  # car acceleration along the path
    "accel_lat_mps2",  # v²κ + lane-change lateral acceleration
    "accel_vert_mps2",  # sprung-mass vertical acceleration (gravity excluded)
    "command_mps2",  # longitudinal command
    "wrist_true_mps2",  # |α_wrist| true
    "wrist_sensed_mps2",  # |α_wrist| Kalman estimate
    "wrist_imu_mps2",  # |raw wrist IMU|
    "lateral_offset_m",  # offset from the right lane's centre
    "lane",
    "lead_gap_m",  # bumper-to-bumper gap to the perceived lead (inf: none)
    "steering_wheel_rad",
    "turn_signal",  # 1 during a lane change or near a junction turn, else 0
    "wrist_true_x_mps2",  # true wrist acceleration per axis (longitudinal, lateral, vertical)
    "wrist_true_y_mps2",
    "wrist_true_z_mps2",
    "wrist_sample_age_s",  # age of the last wrist sample the filter used (0 without faults)
)

#: Kernel columns that trip records do not save.
UNRECORDED_TICK_FIELDS = (
    "turn_signal",
    "wrist_true_x_mps2",
    "wrist_true_y_mps2",
    "wrist_true_z_mps2",
)

#: Per-tick values the env adds to a record: the section's level and index.
ENV_TICK_FIELDS = ("level", "section")

#: Kernel columns saved in trip records, in record order.
RECORDED_KERNEL_TICK_FIELDS = tuple(
    name for name in KERNEL_TICK_FIELDS if name not in UNRECORDED_TICK_FIELDS
)

#: A trip record's per-tick arrays (all of length n_ticks), in order.
TICK_FIELDS = RECORDED_KERNEL_TICK_FIELDS + ENV_TICK_FIELDS

#: Column of each kernel tick field.
TICK_COLUMN = {name: i for i, name in enumerate(KERNEL_TICK_FIELDS)}


class SectionTicks(dict):
    """One section's per-tick signals: kernel tick field name → 1-D float64 array (n ticks)."""

    @classmethod
    def from_columns(cls, columns: np.ndarray) -> SectionTicks:
        """From a ``(len(KERNEL_TICK_FIELDS), n)`` array whose rows follow the schema."""
        if columns.shape[0] != len(KERNEL_TICK_FIELDS):
            raise ValueError(
                f"tick array has {columns.shape[0]} rows, the schema {len(KERNEL_TICK_FIELDS)}"
            )
        return cls(zip(KERNEL_TICK_FIELDS, columns, strict=True))

    @property
    def n_ticks(self) -> int:
        """Number of ticks in the section."""
        return int(len(self["time_s"]))
