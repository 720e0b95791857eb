"""The world against physics: exact lag dynamics, IDM standstill, v²κ, Kalman vs raw IMU."""

import math

import numpy as np
import pytest

from envs import kernel as K
from envs.config import make_env_config
from envs.gym.env import SleepCruiseEnv
from envs.maps.mapfile import save_route
from envs.maps.route import Route, Segment
from envs.sim.numba_backend import NumbaBackend


class ConstantCommand:
    """A seat controller that always commands the same acceleration."""

    compiled = False

    def __init__(self, accel_mps2: float, period_s: float = 0.1) -> None:
        self.accel_mps2 = accel_mps2
        self.period_s = period_s

    def reset(self, *, seed=None) -> None:
        return None

    def command(self, ctx) -> float:
        return self.accel_mps2


def one_segment_route(tmp_path, length_m=2000.0, curvature_1pm=0.0, limit_mps=30.0):
    route = Route(
        segments=(Segment(0.0, length_m, curvature_1pm, limit_mps, 1),),
        junctions=(),
        checkpoints_m=np.array([0.0, length_m / 2, length_m]),
        polyline_xy_m=np.zeros((2, 2)),
    )
    path = tmp_path / "route.json"
    save_route(route, path)
    return str(path)


def empty_road_config(route_path, **kw):
    return make_env_config(
        route={"path": route_path},
        traffic={"density_veh_per_km": 0.0},
        imu={"noise_std_mps2": 0.0, "car_noise_std_mps2": 0.0, "bias_std_mps2": 0.0},
        **kw,
    )


@pytest.mark.parametrize("dt_s", [0.01, 0.005])
def test_longitudinal_lag_matches_analytic_response(tmp_path, dt_s):
    """ȧ = (u − a)/τ from rest with u constant: v(t) = u (t − τ(1 − e^{−t/τ}))."""
    cfg = empty_road_config(one_segment_route(tmp_path), sim={"dt_s": dt_s})
    b = NumbaBackend(cfg)
    b.reset(0)
    u = 1.2
    res = b.drive_section(5.0, ConstantCommand(u))
    t = res.ticks["time_s"]
    tau = cfg.vehicle.actuator_lag_s
    v_exact = u * (t - tau * (1 - np.exp(-t / tau)))
    s_exact = u * (t**2 / 2 - tau * t + tau**2 * (1 - np.exp(-t / tau)))
    np.testing.assert_allclose(res.ticks["speed_mps"], v_exact, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(res.ticks["position_m"], s_exact, rtol=1e-9, atol=1e-9)
    # the checkpoint crossing time is the analytic time of s(t) = 1000 m
    from scipy.optimize import brentq

    t_cross = brentq(
        lambda x: u * (x**2 / 2 - tau * x + tau**2 * (1 - math.exp(-x / tau))) - 1000, 1, 100
    )
    assert res.ata_s == pytest.approx(t_cross, abs=1e-4)


def test_result_independent_of_tick(tmp_path):
    """Exact discretisation: the same trip at 100 Hz and 200 Hz agrees at common instants."""
    route = one_segment_route(tmp_path)
    out = {}
    for dt in (0.01, 0.005):
        b = NumbaBackend(empty_road_config(route, sim={"dt_s": dt}))
        b.reset(0)
        res = b.drive_section(5.0, ConstantCommand(0.8))
        out[dt] = res.ticks
    a, h = out[0.01], out[0.005]
    n = min(a.n_ticks, h.n_ticks // 2)
    for name in ("speed_mps", "position_m"):
        np.testing.assert_allclose(a[name][:n], h[name][1 : 2 * n : 2], rtol=1e-8, atol=1e-9)
    # the wrist is exact for piecewise-constant input (tests/test_wrist.py); driven by the
    # smooth lagged acceleration through its tick mean, it agrees to second order in the tick
    w_a, w_h = a["wrist_true_mps2"][:n], h["wrist_true_mps2"][1 : 2 * n : 2]
    assert np.max(np.abs(w_a - w_h)) < 2e-3 * np.max(np.abs(w_a))


def test_idm_stops_at_standstill_gap_behind_stopped_car():
    s0, T, amax, b, v0 = 2.0, 1.5, 1.5, 2.0, 15.0
    x, v, dt = 0.0, 12.0, 0.01
    lead_x = 250.0
    gaps = []
    for _ in range(12000):
        a = K.idm_accel(v, v0, lead_x - x, v, T, s0, amax, b)
        v_new = max(v + a * dt, 0.0)
        x += 0.5 * (v + v_new) * dt
        v = v_new
        gaps.append(lead_x - x)
    assert min(gaps) >= s0 - 0.01, "never closer than the standstill gap (1 cm: Euler step)"
    assert gaps[-1] == pytest.approx(s0, abs=0.05)
    assert v < 0.05


def test_lateral_acceleration_on_constant_radius_curve(tmp_path):
    radius = 80.0
    cfg = empty_road_config(one_segment_route(tmp_path, curvature_1pm=1 / radius, limit_mps=8.0))
    env = SleepCruiseEnv(cfg, record_ticks=True)
    env.reset(seed=0)
    env.step([5.0])
    t = env.trip_record().ticks
    steady = t["position_m"] > 60.0  # past the curvature easing
    v = t["speed_mps"][steady]
    np.testing.assert_allclose(t["accel_lat_mps2"][steady], v**2 / radius, rtol=1e-3)
    # kinematic bicycle: δ = atan(L/R), wheel = δ × ratio
    wheel = math.atan(cfg.vehicle.wheelbase_m / radius) * cfg.vehicle.steering_ratio
    np.testing.assert_allclose(t["steering_wheel_rad"][steady], wheel, rtol=1e-3)
    # the autopilot holds the curve speed bound sqrt(a_lat,max / κ) or the limit
    params = env.backend.params_at(5.0)
    bound = min(8.0 * params.speed_factor, math.sqrt(params.curve_lat_accel_mps2 * radius))
    assert v.max() <= bound + 0.05


def test_kalman_estimate_beats_raw_imu_in_a_trip():
    env = SleepCruiseEnv({"route": {"length_m": 900.0}}, record_ticks=True)
    env.reset(seed=2)
    done = False
    while not done:
        *_, term, trunc, _ = env.step([6.0])
        done = term or trunc
    t = env.trip_record().ticks
    err_kf = np.sqrt(np.mean((t["wrist_sensed_mps2"] - t["wrist_true_mps2"]) ** 2))
    err_raw = np.sqrt(np.mean((t["wrist_imu_mps2"] - t["wrist_true_mps2"]) ** 2))
    assert err_kf < 0.5 * err_raw


def test_wrist_resonance_makes_jerk_matter(tmp_path):
    """A step in car acceleration overshoots at the wrist (ζ ≈ 0.11): ≈ 1 + exp(−πζ/√(1−ζ²))."""
    cfg = empty_road_config(one_segment_route(tmp_path), vehicle={"actuator_lag_s": 1e-3})
    b = NumbaBackend(cfg)
    b.reset(0)
    res = b.drive_section(5.0, ConstantCommand(1.0, period_s=10.0))
    w = res.ticks["wrist_true_x_mps2"][:300]
    zeta = cfg.wrist.damping_nspm / (2 * math.sqrt(cfg.wrist.stiffness_npm * cfg.wrist.mass_kg))
    overshoot = 1 + math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert w.max() == pytest.approx(overshoot, rel=0.02)


@pytest.mark.parametrize("form", ["physical", "paper"])
def test_kernel_wrist_and_kalman_equal_filterpy_sample_for_sample(form):
    """The loop's per-axis wrist + Kalman code reproduces filterpy's own filter exactly."""
    from envs.infant.kalman import design_wrist_kalman, run_filter_filterpy
    from envs.infant.wrist import discrete_wrist

    cfg = make_env_config(wrist={"form": form})
    dt = cfg.sim.dt_s
    w = discrete_wrist(cfg.wrist, dt)
    kd = design_wrist_kalman(cfg.wrist, cfg.imu, cfg.kalman, dt)
    rng = np.random.default_rng(0)
    n = 6000  # past the end of the gain table's transient
    t = np.arange(n) * dt
    ucar = 1.2 * (t > 5) - 2.0 * (t > 25) + 0.6 * np.sin(2 * np.pi * 0.4 * t)
    imu_err = 0.07 + cfg.imu.noise_std_mps2 * rng.normal(size=n)
    car_err = cfg.imu.car_noise_std_mps2 * rng.normal(size=n)
    wx = np.zeros((1, 2))
    kx = np.asarray(kd.x0, dtype=float).reshape(1, 3).copy()
    est, z = np.empty(n), np.empty(n)
    coeffs = K.wrist_coefficients(w.arrays, kd.arrays)
    for i in range(n):
        g = kd.gains[min(i, len(kd.gains) - 1)]
        _, est[i], z[i] = K.wrist_axis_step(
            wx,
            kx,
            0,
            ucar[i],
            imu_err[i],
            car_err[i],
            coeffs,
            g[0],
            g[1],
            g[2],
        )
    ref = run_filter_filterpy(kd, ucar + car_err, z)
    np.testing.assert_allclose(est, ref, rtol=0, atol=1e-9)
