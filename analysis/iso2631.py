"""ISO 2631-1:1997 frequency weightings Wk (vertical) and Wd (horizontal).

Sources
-------
* ISO 2631-1:1997, Annex A (normative), "Mathematical definition of the frequency
  weightings": the weighting is the product of four analog transfer functions
  (Laplace variable ``s = j 2 pi f``):

  - band-limiting high-pass (2nd-order Butterworth, Q1 = 1/sqrt 2, corner f1)
    ``Hh(s) = 1 / (1 + sqrt2 w1/s + (w1/s)^2)``
  - band-limiting low-pass (2nd-order Butterworth, Q2 = 1/sqrt 2, corner f2)
    ``Hl(s) = 1 / (1 + sqrt2 s/w2 + (s/w2)^2)``
  - acceleration-velocity transition
    ``Ht(s) = (1 + s/w3) / (1 + s/(Q4 w4) + (s/w4)^2)``
  - upward step
    ``Hs(s) = (1 + s/(Q5 w5) + (s/w5)^2) / (1 + s/(Q6 w6) + (s/w6)^2) * (w5/w6)^2``

  with ``w_i = 2 pi f_i`` and the parameters of ISO 2631-1 Annex A (the same values are
  listed in ISO 8041:2005 for its instrument weightings):

  ====  ===  ===  ====  ====  ====  ====  ====  ====  ====
  name  f1   f2   f3    f4    Q4    f5    Q5    f6    Q6
  ====  ===  ===  ====  ====  ====  ====  ====  ====  ====
  Wk    0.4  100  12.5  12.5  0.63  2.37  0.91  3.35  0.91
  Wd    0.4  100  2.0   2.0   0.63  inf   --    inf   --
  ====  ===  ===  ====  ====  ====  ====  ====  ====  ====

  (frequencies in Hz; Wd has no upward step, ``Hs = 1``).
* ISO 2631-1:1997 clause 6 (basic evaluation: weighted r.m.s. acceleration, eq. 1), 6.5
  (vibration total value ``a_v = sqrt(kx^2 awx^2 + ky^2 awy^2 + kz^2 awz^2)``); for
  comfort of a seated person (clause 8) the seat-surface translational axes use
  Wd for x and y, Wk for z, and multiplying factors k = 1.

Digital realisation
-------------------
:func:`weight_signal` filters a sampled signal with a causal IIR cascade made by the
bilinear transform of each analog stage, each prewarped at its own characteristic
frequency (f1, f2, f4 and sqrt(f5 f6)) so that the stage's corner lands exactly.
At the simulator's 100 Hz the standard's 100 Hz band limit lies above the Nyquist
frequency (50 Hz) and the bilinear transform's frequency warping is large above a few
hertz (Wd realised directly at 100 Hz, stages prewarped at their corners, is 8 % low at
16 Hz and 13 % low at 20 Hz). The signal is therefore
first interpolated by an integer factor to an internal rate of at least
``min_internal_rate_hz`` (1 kHz by default; polyphase Kaiser FIR,
:func:`scipy.signal.resample_poly`, flat to 0.01 % and with phases normalised so that
constants stay exactly constant),
filtered there with *all four* stages — the 100 Hz low-pass included, since it now lies
below the internal Nyquist frequency — and decimated back. The input holds nothing
above ``fs/2``, so the result is the analog weighting of the band-limited signal: the
low-pass's in-band effect (−3 % at 50 Hz for fs = 100 Hz) is kept rather than dropped,
and no content above fs/2 is invented. Measured with sinusoids at fs = 100 Hz the
digital gain matches the analog |H| within 0.1 % from 0.25 Hz to 16 Hz and within
0.6 % up to 45 Hz (0.9 x Nyquist, the remainder being the bilinear warping at 1 kHz);
in the last tenth below the Nyquist frequency the resampling filters roll off.
"""

from __future__ import annotations

import functools
import math
from typing import Literal

import numpy as np
from scipy import signal

WeightingKind = Literal["Wk", "Wd"]

#: ISO 2631-1:1997 Annex A parameters (Hz and dimensionless Q); ``inf`` = stage absent.
WEIGHTING_PARAMETERS: dict[str, dict[str, float]] = {
    "Wk": {
        "f1_hz": 0.4,
        "f2_hz": 100.0,
        "f3_hz": 12.5,
        "f4_hz": 12.5,
        "q4": 0.63,
        "f5_hz": 2.37,
        "q5": 0.91,
        "f6_hz": 3.35,
        "q6": 0.91,
    },
    "Wd": {
        "f1_hz": 0.4,
        "f2_hz": 100.0,
        "f3_hz": 2.0,
        "f4_hz": 2.0,
        "q4": 0.63,
        "f5_hz": math.inf,
        "q5": 1.0,
        "f6_hz": math.inf,
        "q6": 1.0,
    },
}

#: Default lowest internal filtering rate of :func:`weight_signal` (Hz).
DEFAULT_MIN_INTERNAL_RATE_HZ = 1000.0

_BUTTERWORTH_INV_Q = math.sqrt(2.0)  # 1/Q for Q = 1/sqrt(2)


def _params(kind: str) -> dict[str, float]:
    try:
        return WEIGHTING_PARAMETERS[kind]
    except KeyError:
        raise ValueError(f"unknown weighting {kind!r}; expected 'Wk' or 'Wd'") from None


def _analog_stages(kind: str) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """The weighting's analog stages as ``(b, a, prewarp_hz)``, polynomials in s (descending).

    Each stage is a ratio of two polynomials of degree <= 2; ``prewarp_hz`` is the
    frequency the bilinear transform should map exactly (the stage's corner).
    """
    p = _params(kind)
    w1, w2, w3, w4 = (2.0 * math.pi * p[k] for k in ("f1_hz", "f2_hz", "f3_hz", "f4_hz"))
    stages: list[tuple[np.ndarray, np.ndarray, float]] = [
        # high-pass: s^2 / (s^2 + sqrt2 w1 s + w1^2)
        (np.array([1.0, 0.0, 0.0]), np.array([1.0, _BUTTERWORTH_INV_Q * w1, w1**2]), p["f1_hz"]),
        # low-pass: w2^2 / (s^2 + sqrt2 w2 s + w2^2)
        (np.array([0.0, 0.0, w2**2]), np.array([1.0, _BUTTERWORTH_INV_Q * w2, w2**2]), p["f2_hz"]),
        # a-v transition: (w4^2/w3 s + w4^2) / (s^2 + w4/Q4 s + w4^2)
        (
            np.array([0.0, w4**2 / w3, w4**2]),
            np.array([1.0, w4 / p["q4"], w4**2]),
            p["f4_hz"],
        ),
    ]
    if math.isfinite(p["f5_hz"]):
        w5, w6 = 2.0 * math.pi * p["f5_hz"], 2.0 * math.pi * p["f6_hz"]
        # upward step; the (w5/w6)^2 factor of Annex A cancels the 1/w5^2, 1/w6^2 normalisation:
        # (s^2 + w5/Q5 s + w5^2) / (s^2 + w6/Q6 s + w6^2)
        stages.append(
            (
                np.array([1.0, w5 / p["q5"], w5**2]),
                np.array([1.0, w6 / p["q6"], w6**2]),
                math.sqrt(p["f5_hz"] * p["f6_hz"]),
            )
        )
    return stages


def weighting_transfer(kind: WeightingKind, f_hz: np.ndarray) -> np.ndarray:
    """Complex analog transfer function H(j 2 pi f) of weighting ``kind`` (ISO 2631-1 Annex A).

    f_hz: frequencies in Hz (> 0). Returns a complex array of the same shape
    (dimensionless: weighted acceleration per unit acceleration).
    """
    f = np.asarray(f_hz, dtype=float)
    s = 2j * math.pi * f
    h = np.ones_like(s)
    for b, a, _ in _analog_stages(kind):
        h = h * np.polyval(b, s) / np.polyval(a, s)
    return h


def weighting_response(kind: WeightingKind, f_hz: np.ndarray) -> np.ndarray:
    """Magnitude |H(j 2 pi f)| of the analog weighting ``kind`` at ``f_hz`` (Hz).

    The values tabulated in ISO 2631-1:1997 Table 3 are ``1000 * |H|`` at the nominal
    one-third-octave frequencies.
    """
    return np.abs(weighting_transfer(kind, f_hz))


def weighting_sos(kind: WeightingKind, fs_hz: float) -> np.ndarray:
    """Second-order sections of the digital weighting at sampling rate ``fs_hz`` (Hz).

    Bilinear transform of each analog stage, prewarped at the stage's corner. All
    stages, the 100 Hz band-limiting low-pass included, must lie below the Nyquist
    frequency: ``fs_hz`` must exceed ``2 * f2 = 200 Hz``. Use :func:`weight_signal`
    for signals sampled more slowly (it oversamples).
    """
    if not fs_hz > 0:
        raise ValueError(f"fs_hz must be positive, got {fs_hz}")
    nyquist_hz = fs_hz / 2.0
    sections = []
    for b, a, prewarp_hz in _analog_stages(kind):
        if prewarp_hz >= nyquist_hz:
            raise ValueError(
                f"{kind}: stage corner {prewarp_hz:g} Hz is not below the Nyquist frequency "
                f"{nyquist_hz:g} Hz; filter at a higher rate (weight_signal oversamples)"
            )
        wp = 2.0 * math.pi * prewarp_hz
        wd = 2.0 * fs_hz * math.tan(math.pi * prewarp_hz / fs_hz)
        c = wp / wd  # H'(s) = H(c s) maps the digital corner onto the analog one
        scale = c ** np.arange(2, -1, -1, dtype=float)
        bz, az = signal.bilinear(b * scale, a * scale, fs=fs_hz)
        sections.append(signal.tf2sos(bz, az))
    return np.vstack(sections)


def oversampling_factor(fs_hz: float, min_internal_rate_hz: float) -> int:
    """Smallest integer M with ``M * fs_hz >= min_internal_rate_hz`` (at least 1)."""
    return max(1, math.ceil(min_internal_rate_hz / fs_hz - 1e-9))


#: Resampling FIR design: half-length in input samples and Kaiser β. Longer and steeper
#: than scipy's resample_poly default (10, 5.0), whose ~0.1 % pass-band ripple would
#: otherwise dominate the weighting error: with (30, 8.6) the ripple is < 0.01 % up to
#: 0.9 x the input's Nyquist frequency.
_RESAMPLE_HALF_LEN = 30
_RESAMPLE_KAISER_BETA = 8.6


@functools.lru_cache(maxsize=16)
def _resampling_filter(m: int, interpolate: bool) -> np.ndarray:
    """Low-pass FIR (cut-off at the low rate's Nyquist frequency) for resampling by ``m``.

    For interpolation each of the ``m`` polyphase components is scaled to unit DC gain,
    so a constant input is interpolated exactly constant (unscaled, the phases differ
    slightly, which would inject a ripple at the input rate and a start-up transient);
    resample_poly multiplies the filter by ``m`` itself.
    """
    h = signal.firwin(2 * _RESAMPLE_HALF_LEN * m + 1, 1.0 / m,
                      window=("kaiser", _RESAMPLE_KAISER_BETA))
    if interpolate:
        for phase in range(m):
            h[phase::m] /= h[phase::m].sum() * m
    h.setflags(write=False)
    return h


def weight_signal(
    accel_mps2: np.ndarray,
    fs_hz: float,
    kind: WeightingKind,
    *,
    min_internal_rate_hz: float = DEFAULT_MIN_INTERNAL_RATE_HZ,
) -> np.ndarray:
    """Frequency-weighted acceleration a_w(t) (m/s²) of a uniformly sampled signal.

    accel_mps2: acceleration samples (m/s², 1-D, finite) at ``fs_hz`` (Hz).
    kind: "Wk" (vertical, z) or "Wd" (horizontal, x and y), ISO 2631-1:1997 Annex A.
    min_internal_rate_hz: the filter runs at ``M * fs_hz >= min_internal_rate_hz``
    (integer M, polyphase interpolation and decimation), see the module docstring.

    The cascade starts in the steady state of a constant input equal to the first
    sample (the weighting has zero gain at DC, so a signal that starts at a non-zero
    level produces no start-up transient from that level). Returns an array the length
    of the input.
    """
    x = np.asarray(accel_mps2, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"accel_mps2 must be 1-D, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("accel_mps2 contains non-finite values")
    if x.size < 2:
        # nothing but a level, which the weighting (zero gain at DC) maps to 0
        return np.zeros_like(x)
    m = oversampling_factor(fs_hz, min_internal_rate_hz)
    fs_int_hz = m * fs_hz
    sos = weighting_sos(kind, fs_int_hz)
    xi = x
    if m > 1:
        xi = signal.resample_poly(x, m, 1, window=np.array(_resampling_filter(m, True)),
                                  padtype="line")
    zi = signal.sosfilt_zi(sos) * xi[0]
    yi, _ = signal.sosfilt(sos, xi, zi=zi)
    y = yi
    if m > 1:
        y = signal.resample_poly(yi, 1, m, window=np.array(_resampling_filter(m, False)),
                                 padtype="line")
    return np.asarray(y[: x.size], dtype=float)


def weighted_rms(
    accel_mps2: np.ndarray,
    fs_hz: float,
    kind: WeightingKind,
    *,
    min_internal_rate_hz: float = DEFAULT_MIN_INTERNAL_RATE_HZ,
) -> float:
    """Frequency-weighted r.m.s. acceleration a_w (m/s²), ISO 2631-1:1997 clause 6, eq. (1).

    ``a_w = sqrt(mean(a_w(t)^2))`` over the whole signal; NaN for an empty signal.
    """
    aw = weight_signal(accel_mps2, fs_hz, kind, min_internal_rate_hz=min_internal_rate_hz)
    if aw.size == 0:
        return float("nan")
    return float(np.sqrt(np.mean(aw**2)))


def overall_vibration_total_mps2(
    ax_mps2: np.ndarray,
    ay_mps2: np.ndarray,
    az_mps2: np.ndarray,
    fs_hz: float,
    *,
    k_xyz: tuple[float, float, float] = (1.0, 1.0, 1.0),
    min_internal_rate_hz: float = DEFAULT_MIN_INTERNAL_RATE_HZ,
) -> float:
    """Vibration total value a_v (m/s²), ISO 2631-1:1997 clause 6.5.

    ``a_v = sqrt(kx² a_wx² + ky² a_wy² + kz² a_wz²)`` with x and y (fore-aft, lateral)
    weighted by Wd and z (vertical) by Wk; ``k_xyz`` defaults to the comfort factors
    k = 1 of clause 8 (seated, seat surface). All three signals are sampled at
    ``fs_hz`` (Hz) and must have the same length.
    """
    signals = [np.asarray(a, dtype=float) for a in (ax_mps2, ay_mps2, az_mps2)]
    if len({s.shape for s in signals}) != 1:
        raise ValueError(f"ax, ay, az must have the same shape, got {[s.shape for s in signals]}")
    kinds: tuple[WeightingKind, WeightingKind, WeightingKind] = ("Wd", "Wd", "Wk")
    total = 0.0
    for k, a, kind in zip(k_xyz, signals, kinds, strict=True):
        total += (k * weighted_rms(a, fs_hz, kind, min_internal_rate_hz=min_internal_rate_hz)) ** 2
    return float(math.sqrt(total))
