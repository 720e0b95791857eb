"""The ego at red lights and stop signs: it stops at or before the line and holds there.

Before the fix the autopilot's brake release below STOP_TAPER_MPS was applied twice (in the
decision and again every tick), so the deceleration near standstill fell as v²: the speed
then decays as 1/t and the distance grows without bound — the ego crept over the line at a
few cm/s and, once past it, drove off through the red light.
"""

from __future__ import annotations

import numpy as np
import pytest

from envs import kernel as K
from envs.config import EnvConfig, make_env_config
from envs.maps.mapfile import save_route
from envs.maps.route import CONTROLS, Junction, Route, Segment
from envs.sim.numba_backend import NumbaBackend

LINE_M = 300.0
RED_UNTIL_S = 90.0


def _junction_route(tmp_path, control: str) -> str:
    route = Route(
        segments=(Segment(0.0, LINE_M, 0.0, 15.0, 1), Segment(LINE_M, 400.0, 0.0, 15.0, 1)),
        junctions=(Junction(LINE_M, control, "straight"),),
        checkpoints_m=np.array([0.0, 700.0]),
        polyline_xy_m=np.zeros((2, 2)),
    )
    path = tmp_path / f"{control}.json"
    save_route(route, path)
    return str(path)


def _backend(tmp_path, control: str) -> NumbaBackend:
    cfg = make_env_config(
        route={"path": _junction_route(tmp_path, control)},
        traffic={"density_veh_per_km": 0.0},
        imu={"noise_std_mps2": 0.0, "car_noise_std_mps2": 0.0, "bias_std_mps2": 0.0},
    )
    b = NumbaBackend(cfg)
    b.reset(0)
    return b


def _red_from_start(b: NumbaBackend) -> None:
    """Junction 0's light red over trip time [0, RED_UNTIL_S), then green."""
    b._trip.signals[0] = [30.0, 3.0, RED_UNTIL_S, 33.0]  # phase 33 s = red's start at t = 0


def _held_at_red(res, level: float, b: NumbaBackend) -> None:
    t, s = res.ticks["time_s"], res.ticks["position_m"]
    v, a = res.ticks["speed_mps"], res.ticks["accel_long_mps2"]
    red = t < RED_UNTIL_S
    # at or before the line while red: the plan stops STOP_MARGIN_M before it; 5 cm covers
    # the actuator lag's overshoot of the per-tick plan (observed: none, 0.04-0.06 m short)
    assert s[red].max() <= LINE_M - K.STOP_MARGIN_M + 0.05, f"level {level}: over the line"
    # it comes to rest and stays at rest, exactly, until green
    i_stop = int(np.argmax(v == 0.0))
    assert v[i_stop] == 0.0 and t[i_stop] < RED_UNTIL_S - 10.0
    held = (t >= t[i_stop]) & red
    assert np.all(v[held] == 0.0) and np.ptp(s[held]) == 0.0
    # and drives on at green
    assert s[-1] > LINE_M + 100.0
    # a smooth final approach: below the taper speed the jerk stays within the jerk of a
    # comfortable-deceleration step through the actuator lag, b/τ (also at the standstill)
    p = b.params_at(level)
    final = (v[:-1] < K.STOP_TAPER_MPS) & red[:-1]
    jerk = np.diff(a) / np.diff(t)
    limit = p.comfort_decel_mps2 / b.config.vehicle.actuator_lag_s
    assert np.abs(jerk[final]).max() <= limit, f"level {level}: stopping jerk"


@pytest.mark.parametrize("level", [0.0, 5.0, 10.0])
def test_autopilot_stops_before_red_light_and_holds(tmp_path, level):
    b = _backend(tmp_path, "signal")
    _red_from_start(b)
    _held_at_red(b.drive_section(level), level, b)


def test_external_controller_stops_before_red_light_and_holds(tmp_path):
    """The seat's external path (the MPC) meets the same red light the same way."""
    from controllers.mpc import OsqpMPC

    b = _backend(tmp_path, "signal")
    _red_from_start(b)
    ctl = OsqpMPC()
    ctl.reset(seed=0)
    res = b.drive_section(5.0, ctl)
    t, s, v = res.ticks["time_s"], res.ticks["position_m"], res.ticks["speed_mps"]
    red = t < RED_UNTIL_S
    assert s[red].max() <= LINE_M
    i_stop = int(np.argmax(v == 0.0))
    assert v[i_stop] == 0.0 and np.all(v[(t >= t[i_stop]) & red] == 0.0)
    assert s[-1] > LINE_M + 100.0


def test_light_just_past_an_uncontrolled_junction_is_seen_in_time(tmp_path):
    """A red light 60 m past an uncontrolled junction: the ego (level 5, 15 m/s, b = 1.6 m/s²,
    so v²/2b = 70 m) must see it before it passes the first junction. Before, it perceived
    only the next junction's line, saw the light 60 m ahead, too late to stop comfortably,
    and drove through the red (kernel.junction_stop_line: 'committed')."""
    first, light = 240.0, LINE_M
    route = Route(
        segments=(
            Segment(0.0, first, 0.0, 15.0, 1),
            Segment(first, light - first, 0.0, 15.0, 1),
            Segment(light, 400.0, 0.0, 15.0, 1),
        ),
        junctions=(Junction(first, "none", "straight"), Junction(light, "signal", "straight")),
        checkpoints_m=np.array([0.0, 700.0]),
        polyline_xy_m=np.zeros((2, 2)),
    )
    save_route(route, tmp_path / "two.json")
    cfg = make_env_config(
        route={"path": str(tmp_path / "two.json")},
        traffic={"density_veh_per_km": 0.0},
        imu={"noise_std_mps2": 0.0, "car_noise_std_mps2": 0.0, "bias_std_mps2": 0.0},
    )
    b = NumbaBackend(cfg)
    b.reset(0)
    b._trip.signals[1] = [30.0, 3.0, RED_UNTIL_S, 33.0]
    res = b.drive_section(5.0)
    t, s = res.ticks["time_s"], res.ticks["position_m"]
    assert s[t < RED_UNTIL_S].max() <= light - K.STOP_MARGIN_M + 0.05


@pytest.mark.parametrize("level", [0.0, 10.0])
def test_autopilot_serves_stop_sign_before_crossing(tmp_path, level):
    """At a stop sign the ego stops within the stop zone, serves the dwell there and only then
    crosses (the dwell counts below 0.3 m/s within STOP_ZONE_M + 1 m of the line)."""
    b = _backend(tmp_path, "stop")
    b._trip.dwell_s[0] = 4.0
    res = b.drive_section(level)
    s, v = res.ticks["position_m"], res.ticks["speed_mps"]
    i_cross = int(np.searchsorted(s, LINE_M, side="right"))
    assert i_cross < len(s), "never crossed"
    before = slice(0, i_cross)
    waiting = (LINE_M - s[before] < K.STOP_ZONE_M + 1.0) & (v[before] < 0.3)
    assert waiting.sum() * b.config.sim.dt_s >= 4.0 - 1e-9
    # and stood short of the stopping point, STOP_MARGIN_M before the line, until it went
    assert s[before][waiting].max() <= LINE_M - K.STOP_MARGIN_M + 0.05


def test_built_trips_never_creep_through_a_red_light():
    """Generated maps with traffic: wherever the ego crosses a signal's line during red it
    drives through at speed (committed on yellow: it could no longer stop comfortably, or
    the line came into view too late), never creeping (before the fix these 8 trips had 10
    red crossings at 0.04-0.18 m/s, 17-26 s into the red)."""
    sig = CONTROLS.index("signal")
    crossings = 0
    for seed in (0, 1, 3, 4):
        for level in (0.0, 5.0):
            cfg = EnvConfig.model_validate(
                {"route": {"length_m": 3000.0}, "traffic": {"density_veh_per_km": 10.0}}
            )
            b = NumbaBackend(cfg)
            scenario = b.reset(seed)
            parts = [b.drive_section(level).ticks for _ in range(scenario.route.n_sections)]
            t = np.concatenate([p["time_s"] for p in parts])
            s = np.concatenate([p["position_m"] for p in parts])
            v = np.concatenate([p["speed_mps"] for p in parts])
            a = scenario.arrays
            for j in np.flatnonzero(a.jct_control == sig):
                i = int(np.searchsorted(s, a.jct_s_m[j], side="right"))
                if i >= len(s):
                    continue
                crossings += 1
                if K.signal_phase(j, t[i], scenario.signals) == 2:
                    assert v[i] > 2.0, f"seed {seed} level {level} junction {j}: crept on red"
    assert crossings >= 40
