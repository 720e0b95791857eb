"""The infant wrist: a mass–spring–damper per axis, excited by the car's acceleration.

docs/model.md#infant-wrist: with x the wrist's displacement relative to the seat (m),

    m ẍ = −k x − c ẋ − m α_car,

and the wrist's absolute acceleration (what the wrist IMU feels, gravity excluded) is

    α_wrist = (−k x − c ẋ) / m                      ("physical", the default), or
    α_wrist = α_car + (−k x − c ẋ) / m              ("paper", the paper's literal formula,
                                                     which counts α_car twice).

State ``[x_m, xdot_mps]``, input α_car (m/s²), output α_wrist (m/s²). As a transfer function
from α_car to α_wrist the physical form is the base-excitation transmissibility
((c/m)s + k/m) / (s² + (c/m)s + k/m); the paper form adds 1 to it. With the default
m = 0.4 kg, k = 50 N/m, c = 1.0 N·s/m: fn ≈ 1.78 Hz, ζ ≈ 0.11 and a peak gain of ≈ 4.5
(physical form) — so jerk matters, not only acceleration.

The model is designed with python-control and discretised exactly (ZOH) for the compiled loop
(:mod:`envs.linear`), so results do not depend on the tick.
"""

from __future__ import annotations

import math

import control
import numpy as np
from scipy.optimize import minimize_scalar

from envs.config import WristConfig
from envs.linear import DiscreteLTI, discretize_zoh


def wrist_feedthrough(cfg: WristConfig) -> float:
    """Feedthrough of α_car into α_wrist: 0 for the physical form, 1 for the paper form."""
    return 1.0 if cfg.form == "paper" else 0.0


def wrist_state_space(cfg: WristConfig) -> control.StateSpace:
    """Continuous wrist model as a python-control ``StateSpace`` (docs/model.md#infant-wrist).

    States ``[x_m, xdot_mps]`` (displacement and velocity relative to the seat), input α_car
    (m/s²), output α_wrist (m/s²) in the form ``cfg.form``.
    """
    m = cfg.mass_kg
    k = cfg.stiffness_npm
    c = cfg.damping_nspm
    A = [[0.0, 1.0], [-k / m, -c / m]]
    B = [[0.0], [-1.0]]
    C = [[-k / m, -c / m]]
    D = [[wrist_feedthrough(cfg)]]
    return control.ss(
        A, B, C, D, inputs=["alpha_car"], outputs=["alpha_wrist"], states=["x_m", "xdot_mps"]
    )


def discrete_wrist(cfg: WristConfig, dt_s: float) -> DiscreteLTI:
    """The wrist model discretised exactly (zero-order hold on α_car) for tick ``dt_s`` (s)."""
    return discretize_zoh(wrist_state_space(cfg), dt_s)


def natural_frequency_hz(cfg: WristConfig) -> float:
    """Undamped natural frequency fn = sqrt(k/m) / 2π, in Hz (≈ 1.78 Hz by default)."""
    return math.sqrt(cfg.stiffness_npm / cfg.mass_kg) / (2.0 * math.pi)


def damping_ratio(cfg: WristConfig) -> float:
    """Damping ratio ζ = c / (2 sqrt(k m)), dimensionless (≈ 0.11 by default)."""
    return cfg.damping_nspm / (2.0 * math.sqrt(cfg.stiffness_npm * cfg.mass_kg))


def _gain_at(sys: control.StateSpace, omega_rps: float) -> float:
    resp = control.frequency_response(sys, [omega_rps])
    return float(np.abs(np.squeeze(resp.complex)))


def _resonance(cfg: WristConfig) -> tuple[float, float]:
    """Frequency (Hz) and value of the peak of |α_wrist / α_car| over frequency."""
    sys = wrist_state_space(cfg)
    wn = 2.0 * math.pi * natural_frequency_hz(cfg)
    omegas = wn * np.logspace(-2.0, 2.0, 4001)
    gains = np.abs(np.squeeze(control.frequency_response(sys, omegas).complex))
    i = int(np.argmax(gains))
    if i == 0 or i == len(omegas) - 1:
        # No interior peak (heavily damped): the supremum is at a band edge.
        return float(omegas[i] / (2.0 * math.pi)), float(gains[i])
    res = minimize_scalar(
        lambda w: -_gain_at(sys, w),
        bounds=(float(omegas[i - 1]), float(omegas[i + 1])),
        method="bounded",
        options={"xatol": 1e-10 * wn},
    )
    return float(res.x / (2.0 * math.pi)), float(-res.fun)


def resonance_frequency_hz(cfg: WristConfig) -> float:
    """Frequency (Hz) at which |α_wrist / α_car| peaks (python-control frequency response)."""
    return _resonance(cfg)[0]


def resonance_gain(cfg: WristConfig) -> float:
    """Peak of |α_wrist / α_car| over frequency, dimensionless (≈ 4.5, physical form)."""
    return _resonance(cfg)[1]
