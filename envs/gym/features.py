"""The paper's 14-number state vector V_i of a section (paper §III-D, eq. state).

Computed from the section's per-tick signals (vectorised numpy, once per section) and the
route's map features, which are known in advance for this section and the next.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.maps.route import SectionInfo

#: command above +this counts as accelerating, below −this as braking (m/s²)
ACCEL_CYCLE_THRESHOLD_MPS2 = 0.2


@dataclass(frozen=True)
class FeatureCarry:
    """What the counters remember across a checkpoint: last pedal mode and turn signal."""

    pedal_mode: int = 0  # −1 braking, +1 accelerating, 0 neither yet
    turn_signal: bool = False


def count_accel_cycles(command_mps2: np.ndarray, carry_mode: int) -> tuple[int, int]:
    """N_acc: accelerations commanded after a braking action. Returns (count, last mode)."""
    u = np.asarray(command_mps2, dtype=float)
    modes = np.where(
        u < -ACCEL_CYCLE_THRESHOLD_MPS2, -1, np.where(u > ACCEL_CYCLE_THRESHOLD_MPS2, 1, 0)
    )
    modes = modes[modes != 0]
    if carry_mode != 0:
        modes = np.concatenate([[carry_mode], modes])
    if modes.size == 0:
        return 0, carry_mode
    n = int(np.count_nonzero((modes[:-1] == -1) & (modes[1:] == 1)))
    return n, int(modes[-1])


def count_rising_edges(flag: np.ndarray, carry_on: bool) -> tuple[int, bool]:
    """N_trn: turn-signal activations (rising edges of the on/off flag)."""
    f = np.asarray(flag) > 0.5
    if f.size == 0:
        return 0, carry_on
    prev = np.concatenate([[carry_on], f[:-1]])
    return int(np.count_nonzero(f & ~prev)), bool(f[-1])


def state_vector(
    sensed_wrist_mps2: np.ndarray,
    command_mps2: np.ndarray,
    turn_signal: np.ndarray,
    steering_wheel_rad: np.ndarray,
    speed_mps: np.ndarray,
    this_section: SectionInfo,
    next_section: SectionInfo,
    carry: FeatureCarry,
) -> tuple[np.ndarray, FeatureCarry]:
    """V_i = [M_max, M_avg, N_acc, N_trn, W, S_avg, S_lmt, N_lt, N_rt, N_st,
    S_lmt_next, N_lt_next, N_rt_next, N_st_next] (SI units; W in rad)."""
    n_acc, mode = count_accel_cycles(command_mps2, carry.pedal_mode)
    n_trn, sig = count_rising_edges(turn_signal, carry.turn_signal)
    has = len(speed_mps) > 0
    v = np.array(
        [
            float(np.max(sensed_wrist_mps2)) if has else 0.0,
            float(np.mean(sensed_wrist_mps2)) if has else 0.0,
            n_acc,
            n_trn,
            float(np.max(np.abs(steering_wheel_rad))) if has else 0.0,
            float(np.mean(speed_mps)) if has else 0.0,
            this_section.speed_limit_mps,
            this_section.n_left,
            this_section.n_right,
            this_section.n_straight,
            next_section.speed_limit_mps,
            next_section.n_left,
            next_section.n_right,
            next_section.n_straight,
        ],
        dtype=np.float64,
    )
    return v, FeatureCarry(pedal_mode=mode, turn_signal=sig)
