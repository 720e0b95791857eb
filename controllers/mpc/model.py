"""Prediction model shared by the MPCs: car longitudinal axis with actuator lag plus wrist.

States (longitudinal axis), in this order (:data:`S`, :data:`V`, :data:`A`, :data:`XW`,
:data:`VW`)::

    x = [s (m), v (m/s), a (m/s²), x_w (m), ẋ_w (m/s)]

Input: the acceleration command u (m/s²), held for one control period.

Continuous dynamics (``docs/model.md``: ego vehicle, infant wrist)::

    ṡ = v,   v̇ = a,   ȧ = (u − a)/τ                  first-order actuator lag τ (s)
    m ẍ_w = −k x_w − c ẋ_w − m a                       wrist relative to the seat
    α_w = (−k x_w − c ẋ_w)/m                           wrist absolute acceleration (m/s²)

so the jerk is j = (u − a)/τ (m/s³) and enters through the lag. The MPCs take the command u
as input (not the jerk with a command integrator): u is exactly what the simulation holds for
a period, the lag already makes the jerk a linear function j = (u − a)/τ of state and input,
and the model stays at five states.

``wrist_form="paper"`` uses the paper's α_w = a + (−k x_w − c ẋ_w)/m instead (arXiv
2506.06459 §III; ``docs/model.md``: it counts the car's acceleration twice).

Discretisation is exact for a piecewise-constant command: the env's zero-order hold
(:func:`envs.linear.discretize_zoh`, python-control ``c2d(..., "zoh")``), so the prediction
equals the simulated lag + wrist response at the sample instants, whatever the period.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np
from numba import njit

from envs.linear import discretize_zoh

# State indices of the longitudinal model.
S, V, A, XW, VW = 0, 1, 2, 3, 4
NX = 5

WRIST_FORMS: tuple[str, ...] = ("physical", "paper")


@dataclass(frozen=True)
class WristParams:
    """Wrist mass–spring–damper per axis (``docs/model.md``: m = 0.4 kg, k = 50 N/m,
    c = 1 N·s/m)."""

    mass_kg: float = 0.4
    stiffness_npm: float = 50.0
    damping_nspm: float = 1.0

    def __post_init__(self) -> None:
        for name in ("mass_kg", "stiffness_npm", "damping_nspm"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"wrist {name} = {value!r}: allowed a finite value > 0")


def zoh(a_c: np.ndarray, b_c: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of the single-input ẋ = A x + B u over ``dt_s``.

    Returns (A_d (n×n), B_d (n×1)) from :func:`envs.linear.discretize_zoh`, the discretisation
    the env's own linear models use (the output row is irrelevant here and set to zero).
    """
    a_c = np.atleast_2d(np.asarray(a_c, dtype=np.float64))
    n = a_c.shape[0]
    b_c = np.asarray(b_c, dtype=np.float64).reshape(n, 1)
    lti = discretize_zoh(control.ss(a_c, b_c, np.zeros((1, n)), [[0.0]]), dt_s)
    return np.array(lti.A), np.array(lti.B).reshape(n, 1)


def wrist_continuous(wrist: WristParams) -> tuple[np.ndarray, np.ndarray]:
    """Wrist axis ẋ = A x + B a_car with x = [x_w (m), ẋ_w (m/s)], input the car's accel."""
    k_m = wrist.stiffness_npm / wrist.mass_kg
    c_m = wrist.damping_nspm / wrist.mass_kg
    a_c = np.array([[0.0, 1.0], [-k_m, -c_m]])
    b_c = np.array([[0.0], [-1.0]])
    return a_c, b_c


def wrist_accel_row(wrist: WristParams) -> np.ndarray:
    """Row c with wrist absolute acceleration (physical form) = c · [x_w, ẋ_w] (m/s²)."""
    return np.array([-wrist.stiffness_npm / wrist.mass_kg, -wrist.damping_nspm / wrist.mass_kg])


def longitudinal_continuous(
    actuator_lag_s: float, wrist: WristParams
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (A, B) of the five-state longitudinal model (see module docstring)."""
    if not (np.isfinite(actuator_lag_s) and actuator_lag_s > 0.0):
        raise ValueError(f"actuator_lag_s = {actuator_lag_s!r}: allowed a finite value > 0")
    a_w, b_w = wrist_continuous(wrist)
    a_c = np.zeros((NX, NX))
    a_c[S, V] = 1.0
    a_c[V, A] = 1.0
    a_c[A, A] = -1.0 / actuator_lag_s
    a_c[XW:, XW:] = a_w
    a_c[XW:, A] = b_w[:, 0]
    b_c = np.zeros((NX, 1))
    b_c[A, 0] = 1.0 / actuator_lag_s
    return a_c, b_c


@dataclass(frozen=True)
class LinearModel:
    """The discretised longitudinal model at one control period.

    ``a_d`` (5×5), ``b_d`` (5,) give x⁺ = a_d x + b_d u exactly under a held command.
    ``wrist_row`` (5,) gives the wrist absolute acceleration c·x (m/s²) at a sample instant;
    jerk at a sample instant is (u − a)/τ (m/s³), see :meth:`jerk`.
    ``lat_a_d`` (2×2), ``lat_b_d`` (2,) step the lateral wrist [x_w, ẋ_w] driven by a held
    lateral acceleration; ``lat_row`` (2,) is its absolute-acceleration row and
    ``lat_feedthrough`` the coefficient of the car's own lateral acceleration (1 for the
    paper form, else 0).
    """

    period_s: float
    actuator_lag_s: float
    wrist: WristParams
    wrist_form: str
    a_d: np.ndarray
    b_d: np.ndarray
    wrist_row: np.ndarray
    lat_a_d: np.ndarray
    lat_b_d: np.ndarray
    lat_row: np.ndarray
    lat_feedthrough: float

    @property
    def key(self) -> tuple[float, float, float, float, float, str]:
        """Everything the matrices depend on (rebuild a solver when this changes)."""
        w = self.wrist
        return (
            self.period_s,
            self.actuator_lag_s,
            w.mass_kg,
            w.stiffness_npm,
            w.damping_nspm,
            self.wrist_form,
        )

    def step(self, x: np.ndarray, u_mps2: float) -> np.ndarray:
        """One period with the command held (exact)."""
        return self.a_d @ x + self.b_d * u_mps2

    def rollout(self, x0: np.ndarray, u_mps2: np.ndarray) -> np.ndarray:
        """States x_0..x_N (shape (N+1, 5)) under the command sequence ``u_mps2`` (N,)."""
        u = np.ascontiguousarray(u_mps2, dtype=np.float64).reshape(-1)
        out = np.empty((u.shape[0] + 1, NX))
        rollout_into(self.a_d, self.b_d, np.asarray(x0, dtype=np.float64), u, out)
        return out

    def jerk(self, accel_mps2: np.ndarray | float, u_mps2: np.ndarray | float) -> np.ndarray:
        """Jerk (m/s³) right after a sample instant: (u − a)/τ."""
        return (np.asarray(u_mps2) - np.asarray(accel_mps2)) / self.actuator_lag_s

    def wrist_accel(self, x: np.ndarray) -> np.ndarray:
        """Wrist absolute acceleration (m/s²) of states ``x`` (..., 5)."""
        return np.asarray(x) @ self.wrist_row


def linear_model(
    period_s: float,
    actuator_lag_s: float,
    wrist: WristParams,
    wrist_form: str = "physical",
) -> LinearModel:
    """Build the exact ZOH model at ``period_s`` for lag ``actuator_lag_s`` and ``wrist``."""
    if wrist_form not in WRIST_FORMS:
        raise ValueError(f"wrist_form = {wrist_form!r}: allowed {WRIST_FORMS}")
    a_c, b_c = longitudinal_continuous(actuator_lag_s, wrist)
    a_d, b_d = zoh(a_c, b_c, period_s)
    # Exact zeros where the structure says so (expm leaves ~1e-17 residues otherwise).
    mask = np.zeros((NX, NX), dtype=bool)
    mask[S, [S, V, A]] = True
    mask[V, [V, A]] = True
    mask[A, A] = True
    mask[XW:, A:] = True
    a_d = np.where(mask, a_d, 0.0)
    row = np.zeros(NX)
    row[XW:] = wrist_accel_row(wrist)
    feed = 1.0 if wrist_form == "paper" else 0.0
    row[A] = feed
    wa, wb = wrist_continuous(wrist)
    lat_a_d, lat_b_d = zoh(wa, wb, period_s)
    return LinearModel(
        period_s=float(period_s),
        actuator_lag_s=float(actuator_lag_s),
        wrist=wrist,
        wrist_form=wrist_form,
        a_d=a_d,
        b_d=b_d[:, 0].copy(),
        wrist_row=row,
        lat_a_d=lat_a_d,
        lat_b_d=lat_b_d[:, 0].copy(),
        lat_row=wrist_accel_row(wrist),
        lat_feedthrough=feed,
    )


@njit(cache=True)
def rollout_into(
    a_d: np.ndarray, b_d: np.ndarray, x0: np.ndarray, u: np.ndarray, out: np.ndarray
) -> None:
    """x_{k+1} = A_d x_k + B_d u_k into ``out`` (N+1, nx), compiled (no per-step allocation)."""
    nx = x0.shape[0]
    for i in range(nx):
        out[0, i] = x0[i]
    for k in range(u.shape[0]):
        for i in range(nx):
            acc = 0.0
            for j in range(nx):
                acc += a_d[i, j] * out[k, j]
            out[k + 1, i] = acc + b_d[i] * u[k]
