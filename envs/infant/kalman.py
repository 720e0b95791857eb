"""Kalman filter on the infant wrist state, designed with filterpy, stepped compiled.

docs/model.md#imus-and-kalman-filter: the wrist IMU samples at the physics rate with noise and
bias; a Kalman filter on the wrist state, driven by the car's own IMU, estimates the wrist
acceleration. docs/architecture.md#performance-intent: the covariance recursion does not depend
on the measurements, so the gains are computed once per configuration with filterpy's
``KalmanFilter`` and applied inside the compiled loop; :func:`run_filter_filterpy` is filterpy's
own filter on the same model, the reference the compiled estimate must equal sample for sample.

Model, per axis, at tick ``dt_s`` (ZOH-exact wrist from :func:`envs.infant.wrist.discrete_wrist`):

    state   s = [x_m, xdot_mps, bias_mps2]                 (bias is the LAST state)
    predict s⁺ = F s + B u_meas,   u_meas = α_car + w,  w ~ N(0, σ_car²)   (car IMU)
    measure z = H s + D α_car + v, v ~ N(0, σ²)                               (wrist IMU)

with F = blockdiag(A_wrist, 1), B = [B_wrist, 0], H = [C_wrist, 1] and D the wrist's
feedthrough (0 physical, 1 paper form). Process noise: the car-IMU noise entering through B,
Q = σ_car² B Bᵀ, plus the bias random walk q_b = σ_rw² dt on the bias. The measurement's
feedthrough is removed before the update, z − D u_meas, in both implementations; in paper form
that residual carries −D w, so R = σ² + D² σ_car² (its correlation with the process noise is
neglected — the filter stays the standard filterpy filter). Initial covariance
P0 = diag(σ_x², (ωn σ_x)², σ_b²) from :class:`envs.config.KalmanConfig` (velocity spread
taken as ωn times the displacement spread), initial state zero.

Tick convention (as :mod:`envs.linear`): at tick k, ``u_meas`` is the car IMU's reading of the
acceleration held over the tick that ends now and ``z`` the wrist IMU's sample at its end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from filterpy.kalman import KalmanFilter
from numba import njit

from envs.config import ImuConfig, KalmanConfig, WristConfig
from envs.infant.wrist import discrete_wrist, natural_frequency_hz
from envs.linear import lti_step

GAIN_TOLERANCE = 1e-12  # converged: gain change per step, and its geometric tail, below this
MAX_GAIN_STEPS = 20_000  # cap on the covariance recursion (200 s at 100 Hz)
R_FLOOR_MPS2_SQ = 1e-12  # keeps the innovation variance positive when all noises are zero


def _frozen(arr: np.ndarray) -> np.ndarray:
    out = np.ascontiguousarray(np.asarray(arr, dtype=np.float64).copy())
    out.setflags(write=False)
    return out


class KalmanArrays(NamedTuple):
    """What the compiled loop applies of a :class:`KalmanDesign` (one argument)."""

    F: np.ndarray  # (3, 3)
    B: np.ndarray  # (3,)
    H: np.ndarray  # (3,)
    D: float
    gains: np.ndarray  # (N, 3)


@dataclass(frozen=True)
class KalmanDesign:
    """A wrist Kalman filter designed for one configuration (arrays float64, read-only).

    Attributes:
        F: state transition, (3, 3); state [x_m, xdot_mps, bias_mps2].
        B: input vector of the car-IMU acceleration (m/s²), (3,).
        H: measurement vector, (3,): wrist acceleration part then 1 for the bias.
        D: feedthrough of u into z (0 physical form, 1 paper form).
        x0: initial state estimate, (3,).
        P0: initial covariance, (3, 3).
        Q: process noise covariance per tick, (3, 3).
        R: measurement noise variance, (m/s²)².
        gains: (N, 3) Kalman gain of steps 0..N−1; step k ≥ N−1 uses gains[N−1], the
            steady-state gain.
        converged: whether the gain settled (see :func:`design_wrist_kalman`) within
            MAX_GAIN_STEPS steps.
        dt_s: the tick, s.
    """

    F: np.ndarray
    B: np.ndarray
    H: np.ndarray
    D: float
    x0: np.ndarray
    P0: np.ndarray
    Q: np.ndarray
    R: float
    gains: np.ndarray
    converged: bool
    dt_s: float

    @property
    def arrays(self) -> KalmanArrays:
        """``(F, B, H, D, gains)`` as one :class:`KalmanArrays` for the compiled loop."""
        return KalmanArrays(self.F, self.B, self.H, self.D, self.gains)

    @property
    def steady_state_gain(self) -> np.ndarray:
        """The gain applied from step N−1 on, (3,)."""
        return self.gains[-1]


def _make_filterpy(
    F: np.ndarray,
    B: np.ndarray,
    H: np.ndarray,
    x0: np.ndarray,
    P0: np.ndarray,
    Q: np.ndarray,
    R: float,
) -> KalmanFilter:
    """filterpy filter with a 1-D state (3,), B as a (3, 1) matrix and u as a (1,) vector."""
    kf = KalmanFilter(dim_x=3, dim_z=1, dim_u=1)
    kf.x = np.array(x0, dtype=np.float64)
    kf.P = np.array(P0, dtype=np.float64)
    kf.F = np.array(F, dtype=np.float64)
    kf.B = np.array(B, dtype=np.float64).reshape(3, 1)
    kf.H = np.array(H, dtype=np.float64).reshape(1, 3)
    kf.Q = np.array(Q, dtype=np.float64)
    kf.R = np.array([[R]], dtype=np.float64)
    return kf


def design_wrist_kalman(
    wrist: WristConfig, imu: ImuConfig, kalman: KalmanConfig, dt_s: float
) -> KalmanDesign:
    """Design the per-axis wrist Kalman filter and precompute its gain sequence (filterpy).

    The covariance recursion (filterpy ``predict``/``update``) is run from P0 until no gain
    entry changes by more than ``GAIN_TOLERANCE`` in one step and the estimated remaining
    distance to the limit (geometric tail of the slowest mode) is below it too (at most
    ``MAX_GAIN_STEPS``);
    the gains of those steps are kept so the compiled filter reproduces filterpy's transient
    exactly and its steady state thereafter. See the module docstring for the model.

    Args:
        wrist: wrist mass–spring–damper and output form (docs/model.md#wrist-output-form).
        imu: wrist-IMU white noise σ (m/s²) and car-IMU white noise σ_car (m/s²).
        kalman: bias random walk (m/s²/√s) and initial spreads (m, m/s²).
        dt_s: tick, s.
    """
    lti = discrete_wrist(wrist, dt_s)
    F = np.zeros((3, 3))
    F[:2, :2] = lti.A
    F[2, 2] = 1.0
    B = np.array([lti.B[0], lti.B[1], 0.0])
    H = np.array([lti.C[0], lti.C[1], 1.0])
    D = lti.D
    sigma_car = imu.car_noise_std_mps2
    Q = sigma_car**2 * np.outer(B, B)
    Q[2, 2] += kalman.bias_random_walk_mps2_per_sqrt_s**2 * lti.dt_s
    R = max(imu.noise_std_mps2**2 + D**2 * sigma_car**2, R_FLOOR_MPS2_SQ)
    wn_rps = 2.0 * math.pi * natural_frequency_hz(wrist)
    sx = kalman.initial_state_std_m
    P0 = np.diag([sx**2, (wn_rps * sx) ** 2, kalman.initial_bias_std_mps2**2])
    x0 = np.zeros(3)

    kf = _make_filterpy(F, B, H, x0, P0, Q, R)
    zero_u = np.zeros(1)
    gains: list[np.ndarray] = []
    converged = False
    previous_change = np.inf
    for _ in range(MAX_GAIN_STEPS):
        kf.predict(u=zero_u)
        kf.update(np.zeros(1))
        gain = np.array(kf.K, dtype=np.float64).reshape(3)
        change = float(np.max(np.abs(gain - gains[-1]))) if gains else np.inf
        gains.append(gain)
        if change < GAIN_TOLERANCE:
            # Geometric tail: the slow (bias) mode contracts by ρ per step, so the gain is
            # still about change·ρ/(1−ρ) from its limit; require that to be small as well.
            rho = min(change / previous_change, 1.0 - 1e-6) if previous_change > 0 else 0.0
            if change * rho / (1.0 - rho) < GAIN_TOLERANCE:
                converged = True
                break
        previous_change = change
    return KalmanDesign(
        F=_frozen(F),
        B=_frozen(B),
        H=_frozen(H),
        D=float(D),
        x0=_frozen(x0),
        P0=_frozen(P0),
        Q=_frozen(Q),
        R=float(R),
        gains=_frozen(np.vstack(gains)),
        converged=converged,
        dt_s=lti.dt_s,
    )


@njit(cache=True, inline="always")
def kalman_step(
    xhat: np.ndarray,
    u_meas: float,
    z: float,
    step_index: int,
    F: np.ndarray,
    B: np.ndarray,
    H: np.ndarray,
    D: float,
    gains: np.ndarray,
) -> float:
    """One filter tick (numba): predict with u_meas, correct with z, return α̂_wrist (m/s²).

    ``xhat`` (state [x_m, xdot_mps, bias_mps2], bias last) is updated in place. The gain is
    ``gains[min(step_index, N−1)]``. The returned estimate is the wrist-acceleration part of
    H·xhat (the bias excluded) plus D·u_meas.
    """
    lti_step(xhat, u_meas, F, B)
    n = xhat.shape[0]
    innovation = z - D * u_meas
    for i in range(n):
        innovation -= H[i] * xhat[i]
    k = min(step_index, gains.shape[0] - 1)
    for i in range(n):
        xhat[i] += gains[k, i] * innovation
    estimate = D * u_meas
    for i in range(n - 1):
        estimate += H[i] * xhat[i]
    return estimate


@njit(cache=True)
def _run_compiled(
    x0: np.ndarray,
    u_meas: np.ndarray,
    z: np.ndarray,
    F: np.ndarray,
    B: np.ndarray,
    H: np.ndarray,
    D: float,
    gains: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    n_steps = u_meas.shape[0]
    xhat = x0.copy()
    estimates = np.empty(n_steps)
    states = np.empty((n_steps, xhat.shape[0]))
    for k in range(n_steps):
        estimates[k] = kalman_step(xhat, u_meas[k], z[k], k, F, B, H, D, gains)
        states[k, :] = xhat
    return estimates, states


def _check_signals(u_meas: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    u = np.ascontiguousarray(np.asarray(u_meas, dtype=np.float64))
    zz = np.ascontiguousarray(np.asarray(z, dtype=np.float64))
    if u.ndim != 1 or zz.shape != u.shape:
        raise ValueError(
            f"u_meas and z must be 1-D arrays of equal length, got {u.shape} and {zz.shape}"
        )
    return u, zz


def run_filter_compiled_states(
    design: KalmanDesign, u_meas: np.ndarray, z: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Compiled filter over a recording: (α̂_wrist (N,) in m/s², posterior states (N, 3))."""
    u, zz = _check_signals(u_meas, z)
    return _run_compiled(design.x0, u, zz, design.F, design.B, design.H, design.D, design.gains)


def run_filter_compiled(design: KalmanDesign, u_meas: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Compiled filter (:func:`kalman_step` in an njit loop): α̂_wrist per sample, m/s².

    Args:
        design: from :func:`design_wrist_kalman`.
        u_meas: car-IMU acceleration per tick, m/s², shape (N,).
        z: wrist-IMU acceleration per tick, m/s², shape (N,).
    """
    return run_filter_compiled_states(design, u_meas, z)[0]


def run_filter_filterpy_states(
    design: KalmanDesign, u_meas: np.ndarray, z: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """filterpy's ``KalmanFilter``, sample by sample: (α̂_wrist (N,), posterior states (N, 3))."""
    u, zz = _check_signals(u_meas, z)
    kf = _make_filterpy(design.F, design.B, design.H, design.x0, design.P0, design.Q, design.R)
    h_wrist = np.array(design.H[:-1])
    estimates = np.empty(u.shape[0])
    states = np.empty((u.shape[0], 3))
    for k in range(u.shape[0]):
        kf.predict(u=np.array([u[k]]))
        kf.update(np.array([zz[k] - design.D * u[k]]))
        x = np.asarray(kf.x, dtype=np.float64).reshape(3)
        states[k] = x
        estimates[k] = float(h_wrist @ x[:-1]) + design.D * u[k]
    return estimates, states


def run_filter_filterpy(design: KalmanDesign, u_meas: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Reference: filterpy's own ``KalmanFilter`` on the same model, α̂_wrist per sample, m/s².

    Slow (tens of µs a sample); for tests and analysis, never inside the 100 Hz loop.
    """
    return run_filter_filterpy_states(design, u_meas, z)[0]
