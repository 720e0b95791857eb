"""The compiled wrist Kalman filter against filterpy's own filter and against the truth.

docs/model.md#imus-and-kalman-filter (wrist IMU, Kalman filter driven by the car IMU) and
docs/architecture.md#performance-intent (gains from filterpy, applied in the compiled loop,
equal to filterpy sample for sample).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from envs.config import ImuConfig, KalmanConfig, WristConfig
from envs.infant.kalman import (
    GAIN_TOLERANCE,
    design_wrist_kalman,
    run_filter_compiled,
    run_filter_compiled_states,
    run_filter_filterpy_states,
)
from envs.infant.wrist import discrete_wrist
from envs.linear import lti_output, lti_step

DT_S = 0.01
DURATION_S = 80.0  # 8000 ticks: past the gain transient (~4600 ticks), into steady state
TRUE_BIAS_MPS2 = 0.05
FORMS = ("physical", "paper")


def car_acceleration(t_s: np.ndarray) -> np.ndarray:
    """A car acceleration with steps (launches, braking) and sinusoids (m/s²)."""
    steps = (
        1.2 * ((t_s >= 3.0) & (t_s < 9.0))
        - 1.8 * ((t_s >= 14.0) & (t_s < 17.5))
        + 0.6 * ((t_s >= 30.0) & (t_s < 41.0))
        - 0.9 * (t_s >= 50.0)
    )
    return steps + 0.4 * np.sin(2 * np.pi * 0.25 * t_s) + 0.25 * np.sin(2 * np.pi * 1.6 * t_s)


def recording(
    form: str, seed: int = 2024, bias_mps2: float = TRUE_BIAS_MPS2
) -> dict[str, np.ndarray]:
    """True wrist response (ZOH model, as the loop steps it), car IMU and wrist IMU."""
    imu = ImuConfig()
    wrist = discrete_wrist(WristConfig(form=form), DT_S)
    n = int(round(DURATION_S / DT_S))
    t_s = DT_S * np.arange(1, n + 1)
    alpha_car = car_acceleration(t_s)
    x = np.zeros(2)
    alpha_wrist = np.empty(n)
    for k in range(n):
        lti_step(x, alpha_car[k], wrist.A, wrist.B)
        alpha_wrist[k] = lti_output(x, alpha_car[k], wrist.C, wrist.D)
    rng = np.random.default_rng(seed)
    u_meas = alpha_car + rng.normal(0.0, imu.car_noise_std_mps2, n)
    z = alpha_wrist + bias_mps2 + rng.normal(0.0, imu.noise_std_mps2, n)
    return {"t_s": t_s, "alpha_wrist": alpha_wrist, "u_meas": u_meas, "z": z}


def design(form: str):
    return design_wrist_kalman(WristConfig(form=form), ImuConfig(), KalmanConfig(), DT_S)


@pytest.mark.parametrize("form", FORMS)
def test_compiled_equals_filterpy_sample_for_sample(form: str) -> None:
    d = design(form)
    rec = recording(form)
    assert rec["z"].shape[0] > d.gains.shape[0] + 1000  # steady-state gain is exercised too
    est_c, states_c = run_filter_compiled_states(d, rec["u_meas"], rec["z"])
    est_f, states_f = run_filter_filterpy_states(d, rec["u_meas"], rec["z"])
    np.testing.assert_allclose(est_c, est_f, rtol=0, atol=1e-9)
    np.testing.assert_allclose(states_c, states_f, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(run_filter_compiled(d, rec["u_meas"], rec["z"]), est_c)


@pytest.mark.parametrize("form", FORMS)
def test_estimate_beats_raw_imu(form: str) -> None:
    d = design(form)
    rec = recording(form)
    est = run_filter_compiled(d, rec["u_meas"], rec["z"])
    rms_est = float(np.sqrt(np.mean((est - rec["alpha_wrist"]) ** 2)))
    rms_raw = float(np.sqrt(np.mean((rec["z"] - rec["alpha_wrist"]) ** 2)))
    assert rms_raw > 0.08  # noise and bias are really there
    assert rms_est < 0.5 * rms_raw, (rms_est, rms_raw)


@pytest.mark.parametrize("form", FORMS)
def test_gains_converge_to_the_riccati_steady_state(form: str) -> None:
    d = design(form)
    assert d.converged
    assert 10 < d.gains.shape[0] < 20_000
    assert np.max(np.abs(d.gains[-1] - d.gains[-2])) < GAIN_TOLERANCE
    assert np.max(np.abs(d.gains[1] - d.gains[0])) > 1e-6  # there is a transient to follow
    # steady state from the discrete algebraic Riccati equation (prior covariance)
    H = d.H.reshape(1, 3)
    P = solve_discrete_are(d.F.T, H.T, d.Q, np.array([[d.R]]))
    K_dare = (P @ H.T / (H @ P @ H.T + d.R)).ravel()
    np.testing.assert_allclose(d.steady_state_gain, K_dare, rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("true_bias_mps2", [TRUE_BIAS_MPS2, -0.12])
def test_bias_estimate_converges_to_true_bias(true_bias_mps2: float) -> None:
    d = design("physical")
    rec = recording("physical", seed=7, bias_mps2=true_bias_mps2)
    _, states = run_filter_compiled_states(d, rec["u_meas"], rec["z"])
    bias_hat = states[:, 2]
    late = rec["t_s"] > DURATION_S - 10.0
    assert abs(float(np.mean(bias_hat[late])) - true_bias_mps2) < 0.01
    assert float(np.max(np.abs(bias_hat[late] - true_bias_mps2))) < 0.03
    early = rec["t_s"] < 0.2
    assert abs(float(np.mean(bias_hat[early])) - true_bias_mps2) > 0.02  # it did move


def test_design_noise_model() -> None:
    """Q: car-IMU noise through B plus the bias random walk; R: wrist IMU (+ D² σ_car²)."""
    imu, kal = ImuConfig(), KalmanConfig()
    phys = design("physical")
    assert phys.D == 0.0
    np.testing.assert_allclose(
        phys.Q[:2, :2], imu.car_noise_std_mps2**2 * np.outer(phys.B[:2], phys.B[:2]), rtol=1e-15
    )
    assert phys.B[2] == 0.0 and phys.F[2, 2] == 1.0 and phys.H[2] == 1.0
    assert phys.Q[2, 2] == pytest.approx(kal.bias_random_walk_mps2_per_sqrt_s**2 * DT_S)
    assert abs(phys.R - imu.noise_std_mps2**2) < 1e-15
    assert phys.P0[2, 2] == pytest.approx(kal.initial_bias_std_mps2**2)
    paper = design("paper")
    assert paper.D == 1.0
    expected_r = imu.noise_std_mps2**2 + imu.car_noise_std_mps2**2
    assert abs(paper.R - expected_r) < 1e-15
