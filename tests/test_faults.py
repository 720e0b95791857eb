"""Wearable faults (envs.faults): the filter predicts through gaps, flags stale estimates,
and never hands a NaN on; with faults off nothing changes."""

from __future__ import annotations

import numpy as np
import pytest

from envs import faults
from envs import kernel as K
from envs.config import ConfigError, make_env_config
from envs.faults import FaultsConfig, kernel_globals, latency_ticks, stale
from envs.gym.env import SleepCruiseEnv

ROUTE = {"route__length_m": 900.0, "sleep__on_wake": "continue", "record_ticks": True}


def _trip(seed: int = 1, level: float = 6.0, **overrides):
    env = SleepCruiseEnv(**ROUTE, **overrides)
    env.reset(options={"trip_seed": seed})
    done = False
    while not done:
        _, _, term, trunc, _ = env.step(np.array([level]))
        done = term or trunc
    return env.trip_record()


def test_faults_off_by_default_and_validated():
    assert not make_env_config().faults.active
    assert FaultsConfig(wrist_latency_s=0.01).active
    with pytest.raises(ConfigError, match=r"faults.wrist_latency_s = 0.6"):
        make_env_config(faults__wrist_latency_s=0.6)
    with pytest.raises(ConfigError, match=r"faults.dropout_rate_hz = -1"):
        make_env_config(faults__dropout_rate_hz=-1)
    assert latency_ticks(0.2, 0.01) == 20 and latency_ticks(0.0, 0.05) == 0


def test_disconnect_predicts_through_the_gap_and_ages_the_estimate():
    start, dur = 20.0, 15.0
    rec = _trip(faults={"disconnect_start_s": start, "disconnect_duration_s": dur})
    t = rec.ticks["time_s"]
    age = rec.ticks["wrist_sample_age_s"]
    sensed = rec.ticks["wrist_sensed_mps2"]
    assert np.all(np.isfinite(sensed)) and np.all(np.isfinite(age))
    inside = (t > start) & (t <= start + dur)
    # the age grows by one tick per tick through the gap, from 0 to the gap's length
    assert np.allclose(np.diff(age[inside]), 0.01, atol=1e-9)
    assert age[inside][-1] == pytest.approx(dur, abs=0.011)
    assert np.all(age[~inside] == 0.0)
    flags = stale(age, FaultsConfig())
    assert flags[inside].mean() > 0.95 and not flags[~inside].any()
    # the observation handed to a controller stays finite through the gap
    assert np.isfinite(rec.sections[["m_max_mps2", "m_avg_mps2"]].to_numpy()).all()


def test_dropout_bursts_leave_no_nan_and_age_grows_through_each():
    rec = _trip(faults={"dropout_rate_hz": 0.3, "dropout_burst_s": 1.0})
    age = rec.ticks["wrist_sample_age_s"]
    assert np.all(np.isfinite(rec.ticks["wrist_sensed_mps2"]))
    d = np.diff(age)
    grows = d > 0
    # inside a burst the age rises by one tick a tick; a sample that arrives resets it to 0
    assert np.allclose(d[grows], 0.01, atol=1e-9)
    assert np.all(age[1:][~grows] == 0.0)
    assert 0.95 <= age.max() <= 1.02  # bursts of 1 s (merged bursts would be longer)
    assert (age > 0).mean() > 0.05  # bursts happened


def test_faults_change_only_the_wrist_estimate_not_the_drive():
    clean = _trip()
    faulty = _trip(
        faults={"wrist_latency_s": 0.2, "car_latency_s": 0.1, "bias_drift_mps2_per_sqrt_s": 0.05,
                "saturation_mps2": 1.0, "dropout_rate_hz": 0.2, "dropout_burst_s": 0.5}
    )
    for name in ("time_s", "position_m", "speed_mps", "wrist_true_mps2"):
        assert np.array_equal(clean.ticks[name], faulty.ticks[name])
    assert not np.array_equal(clean.ticks["wrist_sensed_mps2"], faulty.ticks["wrist_sensed_mps2"])
    assert np.all(np.isfinite(faulty.ticks["wrist_sensed_mps2"]))
    # saturation clips each axis of the raw IMU reading: |reading| <= sqrt(3) × range
    assert faulty.ticks["wrist_imu_mps2"].max() <= np.sqrt(3.0) * 1.0 + 1e-12
    # latency: with no other fault the age of every sample is the latency
    lat = _trip(faults={"wrist_latency_s": 0.2})
    assert np.allclose(lat.ticks["wrist_sample_age_s"][25:], 0.2)


def test_fault_free_filter_is_unchanged_by_an_inactive_fault_section():
    """Faults at their defaults take the fault-free path: bit for bit the same trip."""
    a = _trip(seed=3)
    b = _trip(seed=3, faults={"stale_after_s": 2.0})  # a setting, no fault
    for name in a.ticks:
        assert np.array_equal(a.ticks[name], b.ticks[name]), name


def test_zero_latency_fault_path_equals_the_fault_free_filter():
    """The fault path with a fault that never fires (a disconnect after the trip) runs the
    same filter algebra: the estimate equals the fault-free one to rounding."""
    a = _trip(seed=2)
    b = _trip(seed=2, faults={"disconnect_start_s": 80_000.0, "disconnect_duration_s": 1.0})
    np.testing.assert_allclose(
        b.ticks["wrist_sensed_mps2"], a.ticks["wrist_sensed_mps2"], rtol=1e-12, atol=1e-12
    )


def test_context_carries_the_sample_age():
    env = SleepCruiseEnv(**ROUTE, faults={"disconnect_start_s": 0.0, "disconnect_duration_s": 5.0})
    env.reset(options={"trip_seed": 0})
    env.backend.drive_section(5.0)
    ctx = env.backend.context(5.0)
    assert ctx.wrist_sample_age_s == pytest.approx(env.backend.state.fault_x[K.F_AGE])
    assert np.all(np.isfinite(ctx.wrist_state))


def test_wrist_parameters_drawn_per_trip_around_the_filters_nominal():
    cfg = {"faults": {"wrist_param_spread": 0.2}}
    env = SleepCruiseEnv(**cfg)
    p1 = env.reset(options={"trip_seed": 1}) and env.backend.scenario.wrist_params
    p1_again = SleepCruiseEnv(**cfg).reset(options={"trip_seed": 1}) and p1
    p2 = SleepCruiseEnv(**cfg).backend.reset(2).wrist_params
    assert p1 == p1_again and p1 != p2
    assert SleepCruiseEnv().backend.reset(1).wrist_params == (0.4, 50.0, 1.0)
    # the true wrist follows the drawn parameters; the filter keeps the nominal design
    nominal, drawn = _trip(seed=1), _trip(seed=1, **cfg)
    assert np.array_equal(nominal.ticks["speed_mps"], drawn.ticks["speed_mps"])
    assert not np.allclose(nominal.ticks["wrist_true_mps2"], drawn.ticks["wrist_true_mps2"])
    assert np.all(np.isfinite(drawn.ticks["wrist_sensed_mps2"]))
    many = np.array([SleepCruiseEnv(**cfg).backend.reset(s).wrist_params for s in range(40)])
    log_ratio = np.log(many / np.array([0.4, 50.0, 1.0]))
    assert np.all(np.abs(log_ratio.mean(axis=0)) < 0.1)
    assert np.all((log_ratio.std(axis=0) > 0.12) & (log_ratio.std(axis=0) < 0.3))


def test_the_fault_table_gives_the_switches_the_kernel_globals_and_the_state():
    """Each kernel setting of FaultsConfig (its KernelSetting) is a kernel global, in field
    order after faults_on; a switch alone turns the fault path on; its state is a fault column."""
    settings = faults.KERNEL_SETTINGS
    assert list(settings) == [name for name in FaultsConfig.model_fields if name in settings]
    assert set(FaultsConfig.model_fields) - set(settings) == {"wrist_param_spread", "stale_after_s"}
    names = tuple(s.global_name for s in settings.values())
    assert names == faults.KERNEL_GLOBAL_FIELDS
    i = K.GLOBAL_FIELDS.index("faults_on")
    assert K.GLOBAL_FIELDS[i + 1 : i + 1 + len(names)] == names
    assert set(kernel_globals(FaultsConfig(), 0.01)) == {"faults_on", *names}
    assert ("wrist_sample_age_s", *faults.KERNEL_STATE_FIELDS) == K.FAULT_FIELDS
    assert {"dropout_until_s", "bias_drift_x_mps2"} <= set(faults.KERNEL_STATE_FIELDS)
    one_on = {
        "dropout_rate_hz": 0.1,
        "dropout_burst_s": 1.0,
        "wrist_latency_s": 0.1,
        "car_latency_s": 0.1,
        "bias_drift_mps2_per_sqrt_s": 0.01,
        "saturation_mps2": 3.0,
        "disconnect_start_s": 5.0,
        "disconnect_duration_s": 2.0,
    }
    assert set(one_on) == set(settings)
    for name, value in one_on.items():
        cfg = FaultsConfig(**{name: value})
        assert cfg.active == settings[name].switch, name
        assert kernel_globals(cfg, 0.01)["faults_on"] == (1.0 if cfg.active else 0.0)
    assert {n for n, s in settings.items() if not s.switch} == {
        "dropout_burst_s",
        "disconnect_start_s",
    }


def test_kernel_globals_convert_the_settings():
    off = kernel_globals(FaultsConfig(), 0.01)
    assert off["faults_on"] == 0.0
    assert off["fault_dropout_burst_s"] == 0.01  # at least one tick
    assert off["fault_saturation_mps2"] == 1.0e9  # None: unlimited
    assert off["fault_disconnect_end_s"] == -1.0  # never disconnected
    cfg = FaultsConfig(
        wrist_latency_s=0.2, car_latency_s=0.104, dropout_burst_s=0.5, saturation_mps2=3.0,
        disconnect_start_s=20.0, disconnect_duration_s=15.0,
    )
    on = kernel_globals(cfg, 0.01)
    assert on["faults_on"] == 1.0
    assert on["fault_wrist_latency_ticks"] == 20.0 and on["fault_car_latency_ticks"] == 10.0
    assert on["fault_dropout_burst_s"] == 0.5 and on["fault_saturation_mps2"] == 3.0
    assert on["fault_disconnect_start_s"] == 20.0 and on["fault_disconnect_end_s"] == 35.0
