"""ISO 8608 road profiles and the quarter car against independent physics
(docs/model.md#road-roughness-and-quarter-car)."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from scipy.signal import welch

from envs.config import VehicleConfig
from envs.linear import lti_output, lti_step
from envs.vehicle.roughness import (
    ISO8608_BAND_CYCLES_PER_M,
    ISO8608_GD_N0_M3,
    ISO8608_N0_CYCLES_PER_M,
    discrete_quarter_car,
    quarter_car_state_space,
    road_profile,
)

CLASSES = ("A", "B", "C", "D", "E")


def iso_psd(gd0_m3: float, n: np.ndarray) -> np.ndarray:
    """Gd(n) = Gd(n0)(n/n0)^−2, written here from ISO 8608 independently of the module."""
    return gd0_m3 * (n / 0.1) ** -2.0


def band_variance_m2(gd0_m3: float, lo: float, hi: float) -> float:
    """∫ Gd(n0)(n/n0)^−2 dn over [lo, hi] = Gd(n0) n0² (1/lo − 1/hi)."""
    return gd0_m3 * 0.1**2 * (1.0 / lo - 1.0 / hi)


def test_iso_constants() -> None:
    assert ISO8608_N0_CYCLES_PER_M == 0.1
    assert ISO8608_GD_N0_M3["C"] == 256e-6
    ratios = [
        ISO8608_GD_N0_M3[b] / ISO8608_GD_N0_M3[a]
        for a, b in zip(CLASSES[:-1], CLASSES[1:], strict=True)
    ]
    assert ratios == pytest.approx([4.0] * 4)


def test_profile_psd_matches_iso8608_class_c() -> None:
    dx_m = 0.1
    h = road_profile("C", 10_000.0, dx_m, np.random.default_rng(5))
    assert h.shape == (100_001,)
    n, psd = welch(h, fs=1.0 / dx_m, nperseg=4096)  # one-sided, m²/(cycle/m)
    band = (n > 0.02) & (n < 2.5)
    ratio = psd[band] / iso_psd(256e-6, n[band])
    assert band.sum() > 900
    assert ratio.min() > 1 / 1.6 and ratio.max() < 1.6, (ratio.min(), ratio.max())
    assert np.median(ratio) == pytest.approx(1.0, abs=0.05)
    # nothing outside the band
    above = (n > 3.2) & (n < 4.5)
    assert np.max(psd[above]) < 1e-3 * iso_psd(256e-6, np.array([2.83]))[0]
    lo, hi = ISO8608_BAND_CYCLES_PER_M
    assert np.var(h) == pytest.approx(band_variance_m2(256e-6, lo, hi), rel=0.03)


def test_classes_scale_by_four() -> None:
    profiles = {c: road_profile(c, 2_000.0, 0.1, np.random.default_rng(9)) for c in CLASSES}
    for a, b in zip(CLASSES[:-1], CLASSES[1:], strict=True):
        # same phases, PSD 4× → heights exactly 2×
        np.testing.assert_allclose(profiles[b], 2.0 * profiles[a], rtol=1e-12, atol=1e-15)
        var_ratio = np.var(profiles[b]) / np.var(profiles[a])
        assert var_ratio == pytest.approx(4.0, rel=1e-9)
    # independent draws still scale 4× in PSD on average
    c = road_profile("C", 10_000.0, 0.1, np.random.default_rng(1))
    d = road_profile("D", 10_000.0, 0.1, np.random.default_rng(2))
    _, pc = welch(c, fs=10.0, nperseg=4096)
    _, pd = welch(d, fs=10.0, nperseg=4096)
    assert np.sum(pd) / np.sum(pc) == pytest.approx(4.0, rel=0.1)


def test_none_reproducible_and_clipped_to_nyquist() -> None:
    none = road_profile("none", 100.0, 0.1, np.random.default_rng(0))
    assert none.shape == (1001,) and not np.any(none)
    a = road_profile("B", 500.0, 0.1, np.random.default_rng(42))
    b = road_profile("B", 500.0, 0.1, np.random.default_rng(42))
    np.testing.assert_array_equal(a, b)
    # dx = 0.25 m: Nyquist 2 cycles/m < 2.83, the band is clipped there
    coarse = road_profile("C", 10_000.0, 0.25, np.random.default_rng(3))
    assert np.var(coarse) == pytest.approx(
        band_variance_m2(256e-6, ISO8608_BAND_CYCLES_PER_M[0], 2.0), rel=0.03
    )
    with pytest.raises(ValueError, match="road_class"):
        road_profile("F", 100.0, 0.1, np.random.default_rng(0))


def reference_quarter_car_tf(v: VehicleConfig) -> control.TransferFunction:
    """z̈_s / z_r derived by hand in the Laplace domain.

    (m_s s² + c_s s + k_s) Z_s = (c_s s + k_s) Z_u
    (m_u s² + c_s s + k_s + k_t) Z_u = (c_s s + k_s) Z_s + k_t Z_r
    ⇒ Z_s/Z_r = k_t (c_s s + k_s) / [(m_s s² + c_s s + k_s)(m_u s² + c_s s + k_s + k_t)
                                        − (c_s s + k_s)²],   z̈_s = s² z_s.
    """
    ms, mu = v.sprung_mass_kg, v.unsprung_mass_kg
    ks, cs, kt = v.suspension_stiffness_npm, v.suspension_damping_nspm, v.tyre_stiffness_npm
    body = np.poly1d([ms, cs, ks])
    wheel = np.poly1d([mu, cs, ks + kt])
    coupling = np.poly1d([cs, ks])
    den = body * wheel - coupling * coupling
    num = kt * coupling * np.poly1d([1.0, 0.0, 0.0])
    return control.tf(num.coeffs, den.coeffs)


def test_quarter_car_matches_hand_derived_transfer_function() -> None:
    v = VehicleConfig()
    omegas = 2 * np.pi * np.logspace(-1.5, 2, 80)
    got = np.squeeze(control.frequency_response(quarter_car_state_space(v), omegas).complex)
    ref = np.squeeze(control.frequency_response(reference_quarter_car_tf(v), omegas).complex)
    np.testing.assert_allclose(got, ref, rtol=1e-9)
    # also a non-default vehicle (catches swapped parameters)
    v2 = VehicleConfig(sprung_mass_kg=300.0, unsprung_mass_kg=55.0, suspension_damping_nspm=900.0)
    got2 = np.squeeze(control.frequency_response(quarter_car_state_space(v2), omegas).complex)
    ref2 = np.squeeze(control.frequency_response(reference_quarter_car_tf(v2), omegas).complex)
    np.testing.assert_allclose(got2, ref2, rtol=1e-9)


def test_quarter_car_modes() -> None:
    v = VehicleConfig()
    ks, kt = v.suspension_stiffness_npm, v.tyre_stiffness_npm
    body_hz = math.sqrt(ks * kt / (ks + kt) / v.sprung_mass_kg) / (2 * math.pi)
    hop_hz = math.sqrt((ks + kt) / v.unsprung_mass_kg) / (2 * math.pi)
    wn, _, _ = control.damp(quarter_car_state_space(v), doprint=False)
    modes_hz = np.unique(np.round(wn / (2 * np.pi), 9))
    assert modes_hz.shape == (2,)
    assert modes_hz[0] == pytest.approx(body_hz, rel=0.03)  # ≈ 1.07 Hz
    assert modes_hz[1] == pytest.approx(hop_hz, rel=0.03)  # ≈ 11 Hz
    # transmissibility of road height to body height peaks near the body mode
    tf = reference_quarter_car_tf(v) / control.tf([1.0, 0.0, 0.0], [1.0])
    f_hz = np.linspace(0.3, 3.0, 2000)
    mag = np.abs(np.squeeze(control.frequency_response(tf, 2 * np.pi * f_hz).complex))
    assert f_hz[np.argmax(mag)] == pytest.approx(body_hz, rel=0.1)


def test_stepped_quarter_car_frequency_response() -> None:
    v = VehicleConfig()
    dt_s = 0.001
    lti = discrete_quarter_car(v, dt_s)
    assert lti.D == 0.0
    freqs_hz = np.array([0.5, 1.07, 3.0, 11.0])
    ref = np.squeeze(
        control.frequency_response(reference_quarter_car_tf(v), 2 * np.pi * freqs_hz).complex
    )
    n = int(round(12.0 / dt_s))
    t_end = dt_s * np.arange(1, n + 1)
    keep = t_end > 6.0
    for f_hz, h_ref in zip(freqs_hz, ref, strict=True):
        w = 2 * np.pi * f_hz
        u = 0.01 * np.sin(w * (t_end - dt_s / 2))  # road height held over each tick
        x = np.zeros(4)
        y = np.empty(n)
        for k in range(n):
            lti_step(x, u[k], lti.A, lti.B)
            y[k] = lti_output(x, u[k], lti.C, lti.D)
        basis = np.column_stack([np.sin(w * t_end[keep]), np.cos(w * t_end[keep])])
        (a, b), *_ = np.linalg.lstsq(basis, y[keep] / 0.01, rcond=None)
        assert abs(complex(a, b) - h_ref) < 2e-3 * abs(h_ref), (f_hz, complex(a, b), h_ref)


def test_static_road_step_gives_zero_steady_acceleration() -> None:
    v = VehicleConfig()
    lti = discrete_quarter_car(v, 0.01)
    x = np.zeros(4)
    step_m = 0.05
    acc = np.empty(1500)  # 15 s: body-mode decay rate ζωn ≈ 1.5 /s
    for k in range(acc.size):
        lti_step(x, step_m, lti.A, lti.B)
        acc[k] = lti_output(x, step_m, lti.C, lti.D)
    assert np.max(np.abs(acc[:100])) > 0.5  # the kerb is felt …
    assert np.max(np.abs(acc[-100:])) < 1e-6  # … and then nothing: a level road is still
    np.testing.assert_allclose(x, [step_m, 0.0, step_m, 0.0], atol=1e-8)  # both masses lifted
