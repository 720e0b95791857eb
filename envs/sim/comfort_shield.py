"""The comfort shield's prediction model: what the compiled shield (:mod:`envs.kernel.shield`)
reads, built once per config (docs/model.md#comfort-shield).

The shield predicts the wrist's longitudinal acceleration under a held command u from the
car's acceleration a and the wrist state [x_w, ẋ_w] (the Kalman estimate for the nominal
model). The three states z = [a, x_w, ẋ_w] follow the first-order actuator lag τ and the
wrist's mass–spring–damper (:mod:`envs.infant.wrist`)::

    ȧ = (u − a)/τ,   ẍ_w = −(k/m) x_w − (c/m) ẋ_w − a,   α_w = f·a − (k/m) x_w − (c/m) ẋ_w

(f = 1 for the paper form, else 0), discretised exactly (ZOH, python-control through
:func:`envs.linear.discretize_zoh`) at ``check_step_s``. At sample k the wrist acceleration is
α_k = C A^k z_0 + C (Σ_{i<k} A^i B) u: the rows (C A^k, C Σ A^i B), one set per wrist model.

Models: the nominal wrist (the filter's own, ``EnvConfig.wrist``), and for ``robust`` the
8 corners m, k, c × exp(±``robust_spread``). The corners have no filter of their own: each is
a wrist state driven by the car's acceleration every tick (``bank_a``, ``bank_b``: its ZOH at
the physics tick), which converges to that model's response whatever it starts from
(ζ ≈ 0.11 at 1.78 Hz: a time constant of 0.8 s).

The comfortable deceleration d_c is the braking whose lagged step keeps the nominal wrist at
the bound: bound / (peak of the lagged unit step's wrist response), so a stop braked at d_c
does not wake the infant by its own onset.
"""

from __future__ import annotations

from itertools import product

import control
import numpy as np

from envs.config import EnvConfig, WristConfig
from envs.infant.wrist import discrete_wrist, wrist_feedthrough
from envs.kernel.layout import ShieldArrays
from envs.linear import discretize_zoh

#: the lagged unit step's wrist peak is searched over this long (s): several wrist periods
#: and lag time constants
PEAK_WINDOW_S = 10.0


def shield_wrist_models(config: EnvConfig) -> list[WristConfig]:
    """The wrist models the shield bounds: the nominal one first, then (robust) the 8
    corners of m, k, c × exp(±spread)."""
    nominal = config.wrist
    models = [nominal]
    if config.shield.robust:
        f = float(np.exp(config.shield.robust_spread))
        for sm, sk, sc in product((1.0 / f, f), repeat=3):
            models.append(nominal.model_copy(update={
                "mass_kg": nominal.mass_kg * sm,
                "stiffness_npm": nominal.stiffness_npm * sk,
                "damping_nspm": nominal.damping_nspm * sc,
            }))
    return models


def lag_wrist_system(wrist: WristConfig, actuator_lag_s: float) -> control.StateSpace:
    """The continuous model u → z = [a, x_w, ẋ_w] → α_w (module docstring)."""
    m, k, c = wrist.mass_kg, wrist.stiffness_npm, wrist.damping_nspm
    tau = actuator_lag_s
    a_c = np.array([[-1.0 / tau, 0.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -k / m, -c / m]])
    b_c = np.array([[1.0 / tau], [0.0], [0.0]])
    c_c = np.array([[wrist_feedthrough(wrist), -k / m, -c / m]])
    return control.ss(a_c, b_c, c_c, [[0.0]])


def prediction_rows(
    wrist: WristConfig, actuator_lag_s: float, step_s: float, n_samples: int
) -> np.ndarray:
    """(n_samples, 4) rows r_k with α_k = r_k · (a, x_w, ẋ_w, u) at t = k·step_s, k = 1..n,
    the command u held (exact)."""
    lti = discretize_zoh(lag_wrist_system(wrist, actuator_lag_s), step_s)
    a_d, b_d, c = np.array(lti.A), np.array(lti.B).reshape(3), np.array(lti.C).reshape(3)
    rows = np.empty((n_samples, 4))
    power = np.eye(3)
    gain = np.zeros(3)  # Σ_{i<k} A^i B
    for k in range(n_samples):
        gain = gain + power @ b_d
        power = a_d @ power
        rows[k, :3] = c @ power
        rows[k, 3] = c @ gain
    return rows


def lagged_step_peak(wrist: WristConfig, actuator_lag_s: float, dt_s: float = 0.005) -> float:
    """Peak |α_w| of the wrist at rest under a unit step command through the lag (≥ 1)."""
    n = int(round(PEAK_WINDOW_S / dt_s))
    rows = prediction_rows(wrist, actuator_lag_s, dt_s, n)
    return float(max(np.abs(rows[:, 3]).max(), 1.0))


def comfort_decel_mps2(config: EnvConfig) -> float:
    """d_c (m/s²): the deceleration whose lagged step keeps the nominal wrist at the bound."""
    bound = config.sleep.threshold_mps2 * config.shield.margin
    return bound / lagged_step_peak(config.wrist, config.vehicle.actuator_lag_s)


def shield_arrays(config: EnvConfig) -> ShieldArrays:
    """The kernel's :class:`envs.kernel.ShieldArrays` for ``config`` (rows of every model,
    the corner models' per-tick wrist steps; model 0's bank entries are unused)."""
    sh = config.shield
    n = max(int(round(sh.horizon_s / sh.check_step_s)), 1)
    models = shield_wrist_models(config)
    rows = np.stack(
        [prediction_rows(w, config.vehicle.actuator_lag_s, sh.check_step_s, n) for w in models]
    )
    bank_a = np.zeros((len(models), 2, 2))
    bank_b = np.zeros((len(models), 2))
    for j, w in enumerate(models):
        arrays = discrete_wrist(w, config.sim.dt_s).arrays
        bank_a[j] = arrays.A
        bank_b[j] = arrays.B
    return ShieldArrays(np.ascontiguousarray(rows), bank_a, bank_b)


def shield_globals(config: EnvConfig) -> dict[str, float]:
    """The shield's entries of the kernel's globals record (``shield_*``)."""
    sh = config.shield
    return {
        "shield_on": 1.0 if sh.enabled else 0.0,
        "shield_period_s": sh.period_s,
        "shield_bound_mps2": config.sleep.threshold_mps2 * sh.margin,
        "shield_preempt": 1.0 if sh.preempt_stops else 0.0,
        "shield_comfort_decel_mps2": comfort_decel_mps2(config) if sh.enabled else 0.0,
        "shield_robust": 1.0 if (sh.enabled and sh.robust) else 0.0,
        "shield_lead_decel_mps2": sh.lead_decel_mps2,
        "shield_wrist_cx": -config.wrist.stiffness_npm / config.wrist.mass_kg,
        "shield_wrist_cv": -config.wrist.damping_nspm / config.wrist.mass_kg,
    }
