"""The ZOH wrist model, stepped as the compiled loop steps it, against independent physics.

The reference is the wrist written directly as a transfer function from m, k, c
(docs/model.md#wrist-output-form): physical ((c/m)s + k/m)/(s² + (c/m)s + k/m), paper form that + 1.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from envs.config import WristConfig
from envs.infant.wrist import (
    damping_ratio,
    discrete_wrist,
    natural_frequency_hz,
    resonance_frequency_hz,
    resonance_gain,
    wrist_state_space,
)
from envs.linear import DiscreteLTI, discretize_zoh, lti_output, lti_step

FORMS = ("physical", "paper")


def reference_tf(cfg: WristConfig) -> control.TransferFunction:
    """α_car → α_wrist written independently from m, k, c."""
    m, k, c = cfg.mass_kg, cfg.stiffness_npm, cfg.damping_nspm
    tf = control.tf([c / m, k / m], [1.0, c / m, k / m])
    return tf + 1 if cfg.form == "paper" else tf


def simulate(lti: DiscreteLTI, u: np.ndarray, u_out: np.ndarray | None = None) -> np.ndarray:
    """Step the model as the loop does: x ← A x + B u_k, then y_k = C x + D u_k.

    ``u_out`` (default ``u``) is the input value used in the output equation at the tick's
    end, for inputs that are not piecewise constant.
    """
    u_out = u if u_out is None else u_out
    x = np.zeros(lti.n_states)
    y = np.empty(u.shape[0])
    for i in range(u.shape[0]):
        lti_step(x, u[i], lti.A, lti.B)
        y[i] = lti_output(x, u_out[i], lti.C, lti.D)
    return y


@pytest.mark.parametrize("form", FORMS)
def test_state_space_matches_independent_transfer_function(form: str) -> None:
    cfg = WristConfig(form=form)
    omegas = np.logspace(-1, 2, 50)
    got = np.squeeze(control.frequency_response(wrist_state_space(cfg), omegas).complex)
    ref = np.squeeze(control.frequency_response(reference_tf(cfg), omegas).complex)
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("dt_s", [0.01, 0.002])
def test_step_response_matches_continuous(form: str, dt_s: float) -> None:
    cfg = WristConfig(form=form)
    n = int(round(4.0 / dt_s))
    y = simulate(discrete_wrist(cfg, dt_s), np.ones(n))
    t = dt_s * np.arange(0, n + 1)  # the step is applied at T[0] = 0
    ref = np.squeeze(control.step_response(reference_tf(cfg), T=t).outputs)
    np.testing.assert_allclose(y, ref[1:], rtol=0, atol=1e-9)
    # the physical form starts at 0 and rings towards 1 (a unit step is passed on)
    assert abs(y[-1] - (2.0 if form == "paper" else 1.0)) < 0.05


@pytest.mark.parametrize("form", FORMS)
def test_frequency_response_of_stepped_model(form: str) -> None:
    """Drive the stepped model with a sinusoid; fit gain and phase; compare with the TF."""
    cfg = WristConfig(form=form)
    dt_s = 0.001
    lti = discrete_wrist(cfg, dt_s)
    freqs_hz = np.array([0.3, 1.0, natural_frequency_hz(cfg), 3.0, 8.0])
    ref = np.squeeze(control.frequency_response(reference_tf(cfg), 2 * np.pi * freqs_hz).complex)
    for f_hz, h_ref in zip(freqs_hz, ref, strict=True):
        w = 2 * np.pi * f_hz
        n = int(round(20.0 / dt_s))  # decay time 1/(ζωn) ≈ 0.8 s: 20 s is steady state
        t_end = dt_s * np.arange(1, n + 1)
        u_held = np.sin(w * (t_end - dt_s / 2))  # held over each tick: centred sample
        y = simulate(lti, u_held, u_out=np.sin(w * t_end))  # feedthrough: value at t_end
        keep = t_end > 10.0
        basis = np.column_stack([np.sin(w * t_end[keep]), np.cos(w * t_end[keep])])
        (a, b), *_ = np.linalg.lstsq(basis, y[keep], rcond=None)
        h_sim = complex(a, b)  # y = Re(H e^{jωt}) = a sin + b cos with H = a + j b
        assert abs(h_sim - h_ref) < 5e-4 * abs(h_ref), (f_hz, h_sim, h_ref)


@pytest.mark.parametrize("form", FORMS)
def test_exact_discretisation_independent_of_tick(form: str) -> None:
    cfg = WristConfig(form=form)
    rng = np.random.default_rng(3)
    levels = rng.normal(0.0, 1.5, size=300)  # piecewise constant, one level per 10 ms
    coarse = simulate(discrete_wrist(cfg, 0.01), levels)
    fine = simulate(discrete_wrist(cfg, 0.0025), np.repeat(levels, 4))
    np.testing.assert_allclose(fine[3::4], coarse, rtol=0, atol=1e-9)
    assert np.max(np.abs(coarse)) > 1.0  # the signal is not trivially small


def test_natural_frequency_damping_and_resonance() -> None:
    cfg = WristConfig()
    assert natural_frequency_hz(cfg) == pytest.approx(1.78, abs=0.005)
    assert damping_ratio(cfg) == pytest.approx(0.11, abs=0.005)
    # eigenvalues of the state-space model carry the same fn and ζ
    wn, zeta, _ = control.damp(wrist_state_space(cfg), doprint=False)
    assert wn[0] / (2 * math.pi) == pytest.approx(natural_frequency_hz(cfg), rel=1e-12)
    assert zeta[0] == pytest.approx(damping_ratio(cfg), rel=1e-12)
    # closed-form peak of base-excitation transmissibility
    z = damping_ratio(cfg)
    r2 = (math.sqrt(1 + 8 * z * z) - 1) / (4 * z * z)
    peak = math.sqrt((1 + 4 * z * z * r2) / ((1 - r2) ** 2 + 4 * z * z * r2))
    assert resonance_gain(cfg) == pytest.approx(peak, rel=1e-9)
    assert resonance_gain(cfg) == pytest.approx(4.5, abs=0.15)
    assert resonance_frequency_hz(cfg) == pytest.approx(
        math.sqrt(r2) * natural_frequency_hz(cfg), rel=1e-7
    )
    # more damping, lower peak (the gain is a property of the model, not a constant)
    damped = WristConfig(damping_nspm=4.0)
    assert 1.0 < resonance_gain(damped) < resonance_gain(cfg) / 2


def test_paper_form_differs_by_exactly_alpha_car() -> None:
    rng = np.random.default_rng(11)
    u = np.repeat(rng.normal(0.0, 2.0, size=100), 7)
    phys = simulate(discrete_wrist(WristConfig(form="physical"), 0.01), u)
    paper = simulate(discrete_wrist(WristConfig(form="paper"), 0.01), u)
    np.testing.assert_allclose(paper - phys, u, rtol=0, atol=1e-12)
    assert np.max(np.abs(phys)) > 0.5


def test_discrete_lti_is_frozen_float64() -> None:
    lti = discrete_wrist(WristConfig(), 0.01)
    for arr in (lti.A, lti.B, lti.C):
        assert arr.dtype == np.float64 and arr.flags.c_contiguous and not arr.flags.writeable
    assert lti.A.shape == (2, 2) and lti.B.shape == (2,) and lti.C.shape == (2,)
    with pytest.raises(ValueError):
        lti.A[0, 0] = 1.0


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6])
def test_lti_step_and_output_any_order(n: int) -> None:
    rng = np.random.default_rng(n)
    A, B, C = rng.normal(size=(n, n)), rng.normal(size=n), rng.normal(size=n)
    x = rng.normal(size=n)
    expected = A @ x + B * 0.7
    lti_step(x, 0.7, A, B)
    np.testing.assert_allclose(x, expected, rtol=1e-14, atol=1e-14)
    assert lti_output(x, -0.3, C, 0.5) == pytest.approx(C @ x - 0.15, rel=1e-14)


def test_discretize_zoh_refuses_bad_input() -> None:
    sys = wrist_state_space(WristConfig())
    with pytest.raises(ValueError, match="continuous"):
        discretize_zoh(control.c2d(sys, 0.01), 0.01)
    with pytest.raises(ValueError, match="single-input"):
        discretize_zoh(control.ss(np.eye(2), np.eye(2), np.eye(2), np.zeros((2, 2))), 0.01)
    with pytest.raises(ValueError, match="dt_s"):
        discretize_zoh(sys, 0.0)
