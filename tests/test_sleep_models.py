"""Sleep models against physics: the VDV of a sinusoid has a closed form (ISO 2631-1:1997
§6.3), a short spike and a long moderate shake wake the peak and dose models in opposite
orders, the dose carries across sections, and the env runs with the dose model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.baselines import FixedLevel
from controllers.episode import run_episode
from envs.config import ConfigError, make_env_config
from envs.gym.env import SleepCruiseEnv
from envs.infant.sleep import (
    VdvSleepModel,
    WindowMaxSleepModel,
    make_sleep_model,
    vibration_dose_value,
)

DT = 0.01


def _sine(amp: float, freq_hz: float, duration_s: float) -> np.ndarray:
    t = np.arange(int(round(duration_s / DT))) * DT
    return np.abs(amp * np.sin(2 * np.pi * freq_hz * t))


@pytest.mark.parametrize(("amp", "freq_hz", "duration_s"), [(1.0, 1.0, 10.0), (1.7, 2.5, 30.0)])
def test_vdv_of_a_sinusoid_has_the_closed_form(amp, freq_hz, duration_s) -> None:
    # ∫ (A sin ωt)⁴ dt over whole periods = 3 A⁴ T / 8  →  VDV = A (3T/8)^{1/4}
    expected = amp * (3.0 * duration_s / 8.0) ** 0.25
    a = _sine(amp, freq_hz, duration_s)
    assert vibration_dose_value(a, DT) == pytest.approx(expected, rel=1e-9)
    model = VdvSleepModel(threshold_mps175=100.0, window_s=duration_s)
    assert model.vdv(a, DT)[-1] == pytest.approx(expected, rel=1e-9)


def test_vdv_wakes_when_the_dose_crosses_its_threshold() -> None:
    # A = 1.5 m/s² at 2 Hz: VDV(t) ≈ A (3t/8)^{1/4}; threshold 2.5 → t* = (2.5/1.5)^4 · 8/3
    amp, thr = 1.5, 2.5
    t_star = (thr / amp) ** 4 * 8.0 / 3.0
    model = VdvSleepModel(threshold_mps175=thr, window_s=60.0)
    model.reset()
    idx = model.update(_sine(amp, 2.0, 40.0), DT)
    assert idx >= 0 and abs(idx * DT - t_star) < 0.3  # within a half period


def _spike_then_shake() -> np.ndarray:
    quiet = np.full(int(10 / DT), 0.1)
    spike = np.full(int(0.05 / DT), 3.0)  # 3 m/s² for 50 ms: above the paper's 2 m/s²
    shake = _sine(1.8, 2.0, 40.0)  # 1.8 m/s² peak: never above 2 m/s²; dose ≈ 3.4 in 30 s
    return np.concatenate([quiet, spike, quiet, shake])


def _shake_then_spike() -> np.ndarray:
    quiet = np.full(int(10 / DT), 0.1)
    spike = np.full(int(0.05 / DT), 3.0)
    return np.concatenate([quiet, _sine(1.8, 2.0, 40.0), quiet, spike])


def test_spike_and_shake_wake_the_two_models_in_opposite_orders() -> None:
    cfg = make_env_config(sleep__vdv_threshold_mps175=3.0, sleep__vdv_window_s=30.0).sleep
    peak = make_sleep_model(cfg)
    dose = make_sleep_model(cfg.model_copy(update={"model": "vdv"}))
    assert isinstance(peak, WindowMaxSleepModel) and isinstance(dose, VdvSleepModel)
    spike = np.concatenate([np.full(int(10 / DT), 0.1), np.full(int(0.05 / DT), 3.0)])
    shake = _sine(1.8, 2.0, 40.0)
    for m in (peak, dose):
        m.reset()
    # a short loud spike wakes the peak model only; a long moderate shake the dose model only
    assert peak.update(spike, DT) >= 0 and dose.update(spike, DT) == -1
    for m in (peak, dose):
        m.reset()
    assert peak.update(shake, DT) == -1 and dose.update(shake, DT) >= 0
    # so on a trip with both, the models wake in opposite orders
    for signal, first in ((_spike_then_shake(), "peak"), (_shake_then_spike(), "dose")):
        for m in (peak, dose):
            m.reset()
        t_peak, t_dose = peak.update(signal, DT), dose.update(signal, DT)
        assert t_peak >= 0 and t_dose >= 0
        assert (t_peak < t_dose) == (first == "peak")


def test_the_dose_carries_across_sections() -> None:
    a = _sine(1.8, 2.0, 40.0)
    whole = VdvSleepModel(3.0, 30.0)
    whole.reset()
    i_whole = whole.update(a, DT)
    parts = VdvSleepModel(3.0, 30.0)
    parts.reset()
    offset, i_parts = 0, -1
    for chunk in np.array_split(a, 7):
        i = parts.update(chunk, DT)
        if i >= 0:
            i_parts = offset + i
            break
        offset += len(chunk)
    assert i_whole >= 0 and i_parts == i_whole
    # the window forgets: a dose older than the window does not count
    old = VdvSleepModel(3.0, 5.0)
    old.reset()
    assert old.update(np.concatenate([np.full(400, 2.0), np.zeros(2000)]), DT) == -1
    assert old.update(np.full(200, 1.9), DT) == -1  # 2 s at 1.9: VDV ≈ 2.26 < 3
    # ... while the whole trip's dose, (16·4 + 13.03·2)^{1/4} ≈ 3.08 m/s^1.75, would wake
    long = VdvSleepModel(3.0, 60.0)
    long.reset()
    assert long.update(np.concatenate([np.full(400, 2.0), np.zeros(2000)]), DT) == -1
    assert long.update(np.full(200, 1.9), DT) >= 0


def test_vdv_config_is_validated() -> None:
    with pytest.raises(ConfigError, match=r"sleep\.vdv_threshold_mps175 = -1"):
        make_env_config(sleep__vdv_threshold_mps175=-1)
    with pytest.raises(ConfigError, match=r"sleep\.vdv_window_s = 0"):
        make_env_config(sleep__vdv_window_s=0)
    with pytest.raises(ValueError, match="available"):
        make_sleep_model(make_env_config(sleep__model="nope").sleep)


def test_env_runs_with_the_vdv_model() -> None:
    cfg = {"route": {"length_m": 900.0, "checkpoint_spacing_m": 300.0}}
    env = SleepCruiseEnv(cfg, sleep__model="vdv", sleep__vdv_threshold_mps175=0.5)
    ep = run_episode(FixedLevel(5.0), env, seed=0)
    assert ep.terminated and ep.record.woke  # a tiny dose threshold wakes at once
    env = SleepCruiseEnv(cfg, sleep__model="vdv", sleep__vdv_threshold_mps175=100.0)
    ep = run_episode(FixedLevel(5.0), env, seed=0)
    assert ep.truncated and not ep.record.woke
    assert math.isfinite(ep.total_reward)
