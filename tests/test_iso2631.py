"""ISO 2631-1:1997 frequency weightings Wk and Wd against the standard's Table 3.

Reference values: ISO 2631-1:1997 Table 3, "Principal frequency weightings in
one-third octaves", weighting factors x 1000 at the nominal band frequencies
0.1 Hz ... 80 Hz (bands -10 ... 19). Transcribed via two public copies of the table
(the `search` tool's code corpus); they agree except Wd at 10 Hz (212 in one, 202 in
the other); 202 is used: it is what the standard's own Annex A formula gives (201.7)
and it continues the table's smooth 1/f decay (253 at 8 Hz, 161 at 12.5 Hz).

Tolerance: the table prints three significant figures. The check is that the formula
lies within one unit of the last printed digit (e.g. ±1 for 1054, ±0.1 for 31.2), about
0.1 %–0.3 % — far inside the instrument tolerance ISO 2631-1 defers to ISO 8041 (of the
order of ±1 dB, i.e. +12 %/−11 %, in the pass band; we could not consult ISO 8041
itself, so that figure is not used as the test bound).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from analysis.iso2631 import (
    overall_vibration_total_mps2,
    oversampling_factor,
    weight_signal,
    weighted_rms,
    weighting_response,
    weighting_sos,
)

NOMINAL_HZ = np.array([
    0.1, 0.125, 0.16, 0.2, 0.25, 0.315, 0.4, 0.5, 0.63, 0.8,
    1.0, 1.25, 1.6, 2.0, 2.5, 3.15, 4.0, 5.0, 6.3, 8.0,
    10.0, 12.5, 16.0, 20.0, 25.0, 31.5, 40.0, 50.0, 63.0, 80.0,
])
# ISO 2631-1:1997 Table 3, factor x 1000.
WK_X1000 = np.array([
    31.2, 48.6, 79.0, 121, 182, 263, 352, 418, 459, 477,
    482, 484, 494, 531, 631, 804, 967, 1039, 1054, 1036,
    988, 902, 768, 636, 513, 405, 314, 246, 186, 132,
])
WD_X1000 = np.array([
    62.4, 97.3, 158, 243, 365, 530, 713, 853, 944, 992,
    1011, 1008, 968, 890, 776, 642, 512, 409, 323, 253,
    202, 161, 125, 100, 80.0, 63.2, 49.4, 38.8, 29.5, 21.1,
])
TABLE = {"Wk": WK_X1000, "Wd": WD_X1000}


def last_digit_unit(v: np.ndarray) -> np.ndarray:
    """One unit in the third significant figure of each tabulated value."""
    return 10.0 ** (np.floor(np.log10(v)) - 2)


@pytest.mark.parametrize("kind", ["Wk", "Wd"])
def test_analog_response_matches_table3(kind: str) -> None:
    got = weighting_response(kind, NOMINAL_HZ) * 1000.0
    tab = TABLE[kind]
    err = np.abs(got - tab)
    bad = err > last_digit_unit(tab)
    assert not bad.any(), np.c_[NOMINAL_HZ, tab, got][bad]


def test_analog_response_shape() -> None:
    # Wk: plateau ~0.5 around 1 Hz, unity gain band 4-10 Hz; Wd: unity near 1 Hz, 1/f above 2 Hz
    assert weighting_response("Wk", np.array([1.0]))[0] == pytest.approx(0.482, abs=0.001)
    assert weighting_response("Wd", np.array([1.0]))[0] == pytest.approx(1.011, abs=0.001)
    hi = weighting_response("Wd", np.array([20.0, 40.0]))
    assert hi[0] / hi[1] == pytest.approx(2.0, rel=0.02)
    with pytest.raises(ValueError):
        weighting_response("Wb", np.array([1.0]))  # type: ignore[arg-type]


def sine_gain(kind: str, f_hz: float, fs_hz: float) -> float:
    """Gain of :func:`weight_signal` on a unit sinusoid, measured over whole periods
    in the second half of the record (start-up transient gone)."""
    dur_s = max(40.0, 40.0 / f_hz)
    t = np.arange(0.0, dur_s, 1.0 / fs_hz)
    y = weight_signal(np.sin(2 * np.pi * f_hz * t), fs_hz, kind)
    n = int(round(fs_hz / f_hz * round(f_hz * dur_s / 2)))
    return float(np.sqrt(2.0 * np.mean(y[-n:] ** 2)))


DIGITAL_BANDS_HZ = [0.5, 1.0, 2.0, 4.0, 8.0, 12.5, 16.0]


@pytest.mark.parametrize("kind", ["Wk", "Wd"])
def test_digital_filter_at_100hz_matches_table3(kind: str) -> None:
    """Sinusoids at fs = 100 Hz (the simulator's tick): the measured gain equals the table
    within the table's rounding plus 0.5 % for the digital realisation."""
    for f in DIGITAL_BANDS_HZ:
        tab = TABLE[kind][np.argmin(np.abs(NOMINAL_HZ - f))] / 1000.0
        g = sine_gain(kind, f, 100.0)
        assert abs(g - tab) <= last_digit_unit(np.array([tab * 1000]))[0] / 1000 + 0.005 * tab, (
            f, g, tab)


def test_digital_filter_tracks_analog_up_to_40hz() -> None:
    for kind in ("Wk", "Wd"):
        for f in (0.25, 20.0, 31.5, 40.0):
            g = sine_gain(kind, f, 100.0)
            assert g == pytest.approx(weighting_response(kind, np.array([f]))[0], rel=0.005)


def test_oversampling_and_band_limit() -> None:
    assert oversampling_factor(100.0, 1000.0) == 10
    assert oversampling_factor(2000.0, 1000.0) == 1
    # at 100 Hz the 100 Hz band limit cannot be realised directly ...
    with pytest.raises(ValueError, match="Nyquist"):
        weighting_sos("Wk", 100.0)
    # ... at the internal 1 kHz it is, and the whole cascade follows the analog curve
    f = np.array([0.5, 5.0, 20.0, 50.0])  # up to the 100 Hz input's Nyquist frequency
    _, h = signal.sosfreqz(weighting_sos("Wk", 1000.0), worN=f, fs=1000.0)
    np.testing.assert_allclose(np.abs(h), weighting_response("Wk", f), rtol=0.01)


def test_no_startup_transient_from_constant_level() -> None:
    """A constant (DC) acceleration is weighted to zero from the first sample on."""
    y = weight_signal(np.full(500, 3.0), 100.0, "Wd")
    assert np.max(np.abs(y)) < 1e-9


def test_weighted_rms_and_vibration_total() -> None:
    fs = 100.0
    t = np.arange(0.0, 60.0, 1.0 / fs)
    x = 0.8 * np.sin(2 * np.pi * 1.0 * t)  # Wd(1 Hz) = 1.011
    z = 0.5 * np.sin(2 * np.pi * 5.0 * t)  # Wk(5 Hz) = 1.039
    awx = weighted_rms(x, fs, "Wd")
    awz = weighted_rms(z, fs, "Wk")
    assert awx == pytest.approx(0.8 / math.sqrt(2) * 1.011, rel=0.01)
    assert awz == pytest.approx(0.5 / math.sqrt(2) * 1.039, rel=0.01)
    zero = np.zeros_like(t)
    av = overall_vibration_total_mps2(x, zero, z, fs)
    assert av == pytest.approx(math.hypot(awx, awz), rel=1e-12)
    # y is weighted like x (Wd), with its own comfort factor
    assert overall_vibration_total_mps2(zero, x, zero, fs, k_xyz=(1, 2, 1)) == pytest.approx(
        2 * awx, rel=1e-12)


def test_input_validation() -> None:
    with pytest.raises(ValueError):
        weight_signal(np.array([0.0, np.nan]), 100.0, "Wk")
    with pytest.raises(ValueError):
        overall_vibration_total_mps2(np.zeros(3), np.zeros(4), np.zeros(3), 100.0)
    assert weight_signal(np.array([]), 100.0, "Wk").size == 0
    assert weight_signal(np.array([2.0]), 100.0, "Wk").tolist() == [0.0]
