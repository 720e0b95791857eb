"""Road roughness (ISO 8608) and the quarter-car model that turns it into body acceleration.

docs/model.md#road-roughness-and-quarter-car: vertical motion comes from optional road roughness
(ISO 8608 classes) through a quarter-car model; gravity is not part of the acceleration the
infant model sees (the quarter car's output is the sprung mass's acceleration about its static
position).

ISO 8608 describes a road's vertical displacement by its one-sided spatial PSD

    Gd(n) = Gd(n0) (n / n0)^(−w),   n0 = 0.1 cycles/m,  w = 2,

over the band 0.011–2.83 cycles/m, with Gd(n0) per class A..E (:data:`ISO8608_GD_N0_M3`,
the geometric means of the class bounds, each class 4× the previous).

Quarter car (states [z_s, ż_s, z_u, ż_u], input road height z_r, SI units):

    m_s z̈_s = −k_s (z_s − z_u) − c_s (ż_s − ż_u)
    m_u z̈_u =  k_s (z_s − z_u) + c_s (ż_s − ż_u) − k_t (z_u − z_r)

output z̈_s (m/s²). Its body mode is near sqrt(k_s k_t / (k_s + k_t) / m_s) / 2π (≈ 1.07 Hz by
default), the wheel-hop mode near sqrt((k_s + k_t) / m_u) / 2π (≈ 11 Hz).
"""

from __future__ import annotations

import control
import numpy as np

from envs.config import VehicleConfig
from envs.linear import DiscreteLTI, discretize_zoh

ISO8608_N0_CYCLES_PER_M = 0.1
ISO8608_WAVINESS = 2.0
ISO8608_BAND_CYCLES_PER_M = (0.011, 2.83)
ISO8608_GD_N0_M3: dict[str, float] = {
    "A": 16e-6,
    "B": 64e-6,
    "C": 256e-6,
    "D": 1024e-6,
    "E": 4096e-6,
}


def iso8608_psd_m3(road_class: str, n_cycles_per_m: np.ndarray) -> np.ndarray:
    """One-sided displacement PSD Gd(n) = Gd(n0)(n/n0)^−2 of a class, m³ (= m²/(cycle/m)).

    Zero outside the ISO 8608 band and for class "none".
    """
    n = np.asarray(n_cycles_per_m, dtype=np.float64)
    if road_class == "none":
        return np.zeros_like(n)
    gd0 = _class_gd0(road_class)
    lo, hi = ISO8608_BAND_CYCLES_PER_M
    in_band = (n >= lo) & (n <= hi)
    safe_n = np.where(in_band, n, ISO8608_N0_CYCLES_PER_M)
    return np.where(in_band, gd0 * (safe_n / ISO8608_N0_CYCLES_PER_M) ** (-ISO8608_WAVINESS), 0.0)


def _class_gd0(road_class: str) -> float:
    try:
        return ISO8608_GD_N0_M3[road_class]
    except KeyError:
        allowed = ", ".join(["none", *ISO8608_GD_N0_M3])
        raise ValueError(f"road_class = {road_class!r}: must be one of {allowed}") from None


def road_profile(
    road_class: str, length_m: float, dx_m: float, rng: np.random.Generator
) -> np.ndarray:
    """Road heights (m) of an ISO 8608 class on the grid 0, dx_m, 2 dx_m, … ≥ length_m.

    Random-phase inverse FFT: each frequency bin n_k = k / (M dx) inside the ISO band (clipped
    below the grid's Nyquist frequency 1/(2 dx)) gets a cosine of amplitude
    sqrt(2 Gd(n_k) Δn) and a uniform random phase, so the one-sided PSD is Gd(n) in the band.
    Frequencies below 1/length are not represented (a short road has no long waves).
    Class "none" gives zeros.

    Args:
        road_class: "none" or "A".."E".
        length_m: road length, m (> 0).
        dx_m: grid step, m (> 0); ≤ 1/(2·2.83) ≈ 0.177 m covers the whole ISO band.
        rng: random generator (the same state gives the same road).

    Returns:
        Heights, shape (ceil(length_m / dx_m) + 1,), zero mean over the grid.
    """
    if not (np.isfinite(length_m) and length_m > 0.0):
        raise ValueError(f"length_m = {length_m}: must be a finite number > 0")
    if not (np.isfinite(dx_m) and dx_m > 0.0):
        raise ValueError(f"dx_m = {dx_m}: must be a finite number > 0")
    n_points = int(np.ceil(length_m / dx_m - 1e-9)) + 1
    if road_class == "none":
        return np.zeros(n_points)
    _class_gd0(road_class)
    n_fft = n_points
    freqs = np.fft.rfftfreq(n_fft, d=dx_m)
    dn = 1.0 / (n_fft * dx_m)
    lo, hi = ISO8608_BAND_CYCLES_PER_M
    nyquist = 0.5 / dx_m
    k = np.arange(freqs.size)
    use = (freqs >= lo) & (freqs <= hi) & (k > 0) & (freqs < nyquist)
    amplitude_m = np.zeros(freqs.size)
    amplitude_m[use] = np.sqrt(2.0 * iso8608_psd_m3(road_class, freqs[use]) * dn)
    phase = rng.uniform(0.0, 2.0 * np.pi, size=freqs.size)
    spectrum = 0.5 * n_fft * amplitude_m * np.exp(1j * phase)
    return np.fft.irfft(spectrum, n=n_fft)


def quarter_car_state_space(vehicle: VehicleConfig) -> control.StateSpace:
    """Continuous quarter car as a python-control ``StateSpace`` (see the module docstring).

    States [z_s (m), ż_s (m/s), z_u (m), ż_u (m/s)], input road height z_r (m), output the
    sprung mass's vertical acceleration z̈_s (m/s²).
    """
    ms = vehicle.sprung_mass_kg
    mu = vehicle.unsprung_mass_kg
    ks = vehicle.suspension_stiffness_npm
    cs = vehicle.suspension_damping_nspm
    kt = vehicle.tyre_stiffness_npm
    A = [
        [0.0, 1.0, 0.0, 0.0],
        [-ks / ms, -cs / ms, ks / ms, cs / ms],
        [0.0, 0.0, 0.0, 1.0],
        [ks / mu, cs / mu, -(ks + kt) / mu, -cs / mu],
    ]
    B = [[0.0], [0.0], [0.0], [kt / mu]]
    C = [[-ks / ms, -cs / ms, ks / ms, cs / ms]]
    D = [[0.0]]
    return control.ss(
        A,
        B,
        C,
        D,
        inputs=["z_road_m"],
        outputs=["zddot_sprung_mps2"],
        states=["z_s_m", "zdot_s_mps", "z_u_m", "zdot_u_mps"],
    )


def discrete_quarter_car(vehicle: VehicleConfig, dt_s: float) -> DiscreteLTI:
    """The quarter car discretised with a zero-order hold for tick ``dt_s`` (s).

    ZOH holds the road height z_r constant between ticks: the loop samples the road at the
    ego's position once per tick, so road detail shorter than speed × dt_s is not seen (and
    spatial frequencies above 1/(2 · speed · dt_s) cycles/m alias).
    """
    return discretize_zoh(quarter_car_state_space(vehicle), dt_s)
