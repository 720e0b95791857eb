"""The infant's wrist, its IMU and the car's, their wearable faults, and the Kalman filter per tick.

The true wrist (a mass–spring–damper per axis, exact ZOH, :mod:`envs.infant.wrist`) is driven
by the car's acceleration; the wrist IMU reads it with a per-trip bias and white noise, the car
IMU reads the car's acceleration with white noise, and the filter (:mod:`envs.infant.kalman`,
designed with filterpy) estimates the wrist's acceleration from both. The loop only applies the
models' matrices and the filter's precomputed gains (:func:`wrist_coefficients`).

Wearable faults (:mod:`envs.faults`) run in :func:`wrist_fault_tick`, the path taken when any
is on. Each fault is one function here, called from one place: a fault that loses wrist samples
from :func:`wrist_sample_lost` (:func:`dropout_lost`, :func:`disconnect_lost`), a fault that
distorts the wrist IMU's reading where :func:`wrist_fault_tick` forms it
(:func:`drifted_bias_mps2`, :func:`saturated`); latency is the delay line itself. A fault's
settings reach it as globals ``g.<global_name>`` (its :class:`envs.faults.KernelSetting`), its
state as its columns of ``fault_x`` (``FAULT[name]``, ``F_*``). Accelerations in m/s², times in s.
"""

from __future__ import annotations

import math

from numba import njit

from envs.kernel.layout import (
    E_KF_STEP,
    E_TICK,
    F_AGE,
    F_DRIFT_X,
    F_DROP_UNTIL,
    O_WAGE,
    O_WTRUE_X,
    R_SENSOR,
    rng_normal_pair,
    rng_uniform,
)


@njit(cache=True, _nrt=False)
def wrist_coefficients(wrist, kalman):
    """The wrist model's and the Kalman filter's entries as one tuple of 25 floats.

    Order: wrist A00, A01, A10, A11, B0, B1, C0, C1, D; filter F (row-major, 9), B (3), H (3),
    D. Scalars rather than arrays: the loop reads them without reference counting.
    """
    A = wrist.A
    B = wrist.B
    C = wrist.C
    F = kalman.F
    Bk = kalman.B
    H = kalman.H
    return (
        A[0, 0], A[0, 1], A[1, 0], A[1, 1], B[0], B[1], C[0], C[1], wrist.D,
        F[0, 0], F[0, 1], F[0, 2], F[1, 0], F[1, 1], F[1, 2], F[2, 0], F[2, 1], F[2, 2],
        Bk[0], Bk[1], Bk[2], H[0], H[1], H[2], kalman.D,
    )  # fmt: skip


@njit(cache=True, inline="always")
def wrist_axis_step(w_x, kf_x, ax, ucar, imu_error, car_error, c, k0, k1, k2):
    """One tick of one axis: true wrist (exact ZOH), wrist IMU, car IMU, Kalman filter.

    ``w_x[ax]`` = [x_m, xdot_mps] (true wrist), ``kf_x[ax]`` = [x̂, x̂dot, b̂] (estimate), both
    updated in place. ``imu_error`` = bias + noise of the wrist IMU, ``car_error`` = noise of
    the car IMU (m/s²); ``c``: :func:`wrist_coefficients`; (k0, k1, k2) is this step's Kalman
    gain (designed with filterpy, envs.infant.kalman). Same algebra as
    envs.infant.kalman.kalman_step,
    written on scalars for the loop. Returns (true α_wrist, estimated α_wrist, wrist IMU
    reading) in m/s².
    """
    x0 = w_x[ax, 0]
    x1 = w_x[ax, 1]
    n0 = c[0] * x0 + c[1] * x1 + c[4] * ucar
    n1 = c[2] * x0 + c[3] * x1 + c[5] * ucar
    w_x[ax, 0] = n0
    w_x[ax, 1] = n1
    wtrue = c[6] * n0 + c[7] * n1 + c[8] * ucar
    z = wtrue + imu_error
    u = ucar + car_error
    e0 = kf_x[ax, 0]
    e1 = kf_x[ax, 1]
    e2 = kf_x[ax, 2]
    p0 = c[9] * e0 + c[10] * e1 + c[11] * e2 + c[18] * u
    p1 = c[12] * e0 + c[13] * e1 + c[14] * e2 + c[19] * u
    p2 = c[15] * e0 + c[16] * e1 + c[17] * e2 + c[20] * u
    D = c[24]
    innov = z - D * u - (c[21] * p0 + c[22] * p1 + c[23] * p2)
    p0 += k0 * innov
    p1 += k1 * innov
    p2 += k2 * innov
    kf_x[ax, 0] = p0
    kf_x[ax, 1] = p1
    kf_x[ax, 2] = p2
    west = D * u + c[21] * p0 + c[22] * p1
    return wtrue, west, z


@njit(cache=True, _nrt=False)
def dropout_lost(fx, frng, g, t):
    """Dropout: from time t (s), a burst of ``fault_dropout_burst_s`` starts with probability
    1 − exp(−rate·dt) (a Poisson process, ``fault_dropout_rate_hz``) when none lasts; True
    while one lasts (until ``fx[F_DROP_UNTIL]``)."""
    if t >= fx[F_DROP_UNTIL] and g.fault_dropout_rate_hz > 0.0:
        if rng_uniform(frng, 0) < 1.0 - math.exp(-g.fault_dropout_rate_hz * g.dt_s):
            fx[F_DROP_UNTIL] = t + g.fault_dropout_burst_s
    return t < fx[F_DROP_UNTIL]


@njit(cache=True, _nrt=False)
def disconnect_lost(g, t):
    """Disconnect: True when the tick from t (s) ends inside the window
    (``fault_disconnect_start_s``, ``fault_disconnect_end_s``]; never when the end is ≤ 0."""
    t1 = t + g.dt_s
    if g.fault_disconnect_end_s > 0.0:
        if g.fault_disconnect_start_s < t1 <= g.fault_disconnect_end_s:
            return True
    return False


@njit(cache=True, _nrt=False)
def wrist_sample_lost(fx, frng, g, t):
    """Whether this tick's wrist sample never reaches the filter: any sample-losing fault.
    Each is evaluated every tick (a fault may draw from the fault stream ``frng``)."""
    lost = dropout_lost(fx, frng, g, t)
    if disconnect_lost(g, t):
        lost = True
    return lost


@njit(cache=True, _nrt=False)
def drifted_bias_mps2(fx, frng, g, ax):
    """Bias drift: the wrist IMU bias's random walk on axis ``ax`` takes this tick's step
    (σ = ``fault_bias_drift_mps2_per_sqrt_s`` × √dt, from the fault stream) and is returned
    (m/s², kept in ``fx[F_DRIFT_X + ax]``)."""
    drift = g.fault_bias_drift_mps2_per_sqrt_s * math.sqrt(g.dt_s)
    if drift > 0.0:
        d0, _ = rng_normal_pair(frng, 0)
        fx[F_DRIFT_X + ax] += drift * d0
    return fx[F_DRIFT_X + ax]


@njit(cache=True, _nrt=False)
def saturated(z, g):
    """Saturation: the reading z (m/s²) clipped to ± ``fault_saturation_mps2``."""
    sat = g.fault_saturation_mps2
    if z > sat:
        return sat
    if z < -sat:
        return -sat
    return z


@njit(cache=True, _nrt=False)
def wrist_fault_tick(state, imu_bias, c, gains, gi, u_x, u_y, u_z, g, t, tick, out, row):
    """One tick of the wrist, both IMUs and the filter with wearable faults (envs.faults).

    The true wrist moves as in :func:`wrist_axis_step` under the car's acceleration (u_x, u_y,
    u_z) and the sensor noise is drawn from the same stream in the same order. The wrist IMU
    reading (bias ``imu_bias`` + drift + noise, clipped at the saturation) and the car IMU
    reading enter a delay line (``state.fault_buf``); the filter predicts with the car reading
    ``fault_car_latency_ticks`` old and updates with the wrist reading
    ``fault_wrist_latency_ticks`` old, unless that sample is lost (:func:`wrist_sample_lost`)
    or not yet arrived: then it only predicts, and the age of its last wrist sample
    (``fault_x[F_AGE]``, s) grows. Gain ``gains[gi]`` is used for an update; ``c``:
    :func:`wrist_coefficients`; ``tick``: the trip's tick count at time t (s).
    Writes the true per-axis wrist accelerations to ``out[row]``. Returns (|true α_wrist|,
    |estimated α_wrist|, |wrist IMU reading|, whether the filter updated).
    """
    w_x = state.w_x
    kf_x = state.kf_x
    buf = state.fault_buf
    fx = state.fault_x
    frng = state.fault_rng
    rng = state.rng
    dt = g.dt_s
    n_buf = buf.shape[0]
    lat_w = int(g.fault_wrist_latency_ticks)
    lat_c = int(g.fault_car_latency_ticks)
    lost = wrist_sample_lost(fx, frng, g, t)
    update = (not lost) and tick >= lat_w
    slot = tick % n_buf
    zslot = (tick - lat_w) % n_buf
    uslot = (tick - lat_c) % n_buf
    k0 = gains[gi, 0]
    k1 = gains[gi, 1]
    k2 = gains[gi, 2]
    D = c[24]
    wt2 = 0.0
    ws2 = 0.0
    wi2 = 0.0
    for ax in range(3):
        if ax == 0:
            ucar = u_x
        elif ax == 1:
            ucar = u_y
        else:
            ucar = u_z
        n_imu, n_car = rng_normal_pair(rng, R_SENSOR)
        x0 = w_x[ax, 0]
        x1 = w_x[ax, 1]
        n0 = c[0] * x0 + c[1] * x1 + c[4] * ucar
        n1 = c[2] * x0 + c[3] * x1 + c[5] * ucar
        w_x[ax, 0] = n0
        w_x[ax, 1] = n1
        wtrue = c[6] * n0 + c[7] * n1 + c[8] * ucar
        zr = wtrue + imu_bias[ax] + drifted_bias_mps2(fx, frng, g, ax) + g.imu_noise_mps2 * n_imu
        zr = saturated(zr, g)
        buf[slot, ax] = zr
        buf[slot, 3 + ax] = ucar + g.car_noise_mps2 * n_car
        u = buf[uslot, 3 + ax] if tick >= lat_c else 0.0
        e0 = kf_x[ax, 0]
        e1 = kf_x[ax, 1]
        e2 = kf_x[ax, 2]
        p0 = c[9] * e0 + c[10] * e1 + c[11] * e2 + c[18] * u
        p1 = c[12] * e0 + c[13] * e1 + c[14] * e2 + c[19] * u
        p2 = c[15] * e0 + c[16] * e1 + c[17] * e2 + c[20] * u
        if update:
            innov = buf[zslot, ax] - D * u - (c[21] * p0 + c[22] * p1 + c[23] * p2)
            p0 += k0 * innov
            p1 += k1 * innov
            p2 += k2 * innov
        kf_x[ax, 0] = p0
        kf_x[ax, 1] = p1
        kf_x[ax, 2] = p2
        west = D * u + c[21] * p0 + c[22] * p1
        out[row, O_WTRUE_X + ax] = wtrue
        wt2 += wtrue * wtrue
        ws2 += west * west
        wi2 += zr * zr
    if update:
        fx[F_AGE] = lat_w * dt
    else:
        fx[F_AGE] += dt
    return math.sqrt(wt2), math.sqrt(ws2), math.sqrt(wi2), update


@njit(cache=True, _nrt=False, forceinline=True)
def wrist_tick(state, trip, kalman, wk, g, a_x, a_y, a_z, t, out, row):
    """One tick of the wrist, both IMUs and the Kalman filter under the car's acceleration
    (a_x along the path, a_y lateral, a_z vertical; m/s²) over the tick from time t (s).

    Without faults (``g.faults_on`` 0) each axis runs :func:`wrist_axis_step` and the filter's
    gain sequence advances every tick; with faults :func:`wrist_fault_tick`, the sequence
    advancing with the filter's updates. ``wk``: :func:`wrist_coefficients`. Writes the true
    per-axis accelerations and the wrist sample's age to ``out[row]``. Returns the squared
    norms (true α_wrist, estimated α_wrist, wrist IMU reading) in (m/s²)².
    """
    ego = state.ego
    kf_gains = kalman.gains
    imu_bias = trip.imu_bias_mps2
    kstep = int(ego[E_KF_STEP])
    gi = kstep if kstep < kf_gains.shape[0] else kf_gains.shape[0] - 1
    wt2 = 0.0
    ws2 = 0.0
    wi2 = 0.0
    if g.faults_on > 0.5:
        w_true, w_sensed, w_imu, updated = wrist_fault_tick(
            state, imu_bias, wk, kf_gains, gi, a_x, a_y, a_z, g, t, int(ego[E_TICK]), out, row
        )
        if updated:  # the gain sequence advances with the filter's updates
            ego[E_KF_STEP] = kstep + 1
        wt2 = w_true * w_true
        ws2 = w_sensed * w_sensed
        wi2 = w_imu * w_imu
        out[row, O_WAGE] = state.fault_x[F_AGE]
        return wt2, ws2, wi2
    ego[E_KF_STEP] = kstep + 1
    out[row, O_WAGE] = 0.0
    rng = state.rng
    w_x = state.w_x
    kf_x = state.kf_x
    for ax in range(3):
        if ax == 0:
            ucar = a_x
        elif ax == 1:
            ucar = a_y
        else:
            ucar = a_z
        n_imu, n_car = rng_normal_pair(rng, R_SENSOR)
        wtrue, west, z = wrist_axis_step(
            w_x,
            kf_x,
            ax,
            ucar,
            imu_bias[ax] + g.imu_noise_mps2 * n_imu,
            g.car_noise_mps2 * n_car,
            wk,
            kf_gains[gi, 0],
            kf_gains[gi, 1],
            kf_gains[gi, 2],
        )
        out[row, O_WTRUE_X + ax] = wtrue
        wt2 += wtrue * wtrue
        ws2 += west * west
        wi2 += z * z
    return wt2, ws2, wi2
