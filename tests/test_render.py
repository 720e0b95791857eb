"""Frames (envs.gym.render) and trip videos (``sleepcruise show``): each thing is drawn where the
simulation and the trip record put it."""

from __future__ import annotations

import numpy as np
import pytest

from envs import kernel as K
from envs.gym.env import SleepCruiseEnv
from envs.gym.record import TripRecord
from envs.gym.render import (
    EGO_RGB,
    FRAME_SHAPE,
    PHASE_RGB,
    TRAFFIC_RGB,
    FrameLayout,
    frame_indices,
    record_frames,
)
from envs.maps.route import CONTROLS

LAYOUT = FrameLayout()
SHORT = {"route": {"length_m": 900.0, "checkpoint_spacing_m": 300.0}}


def _px(frame: np.ndarray, x: float, y: float) -> tuple[int, ...]:
    return tuple(int(c) for c in frame[int(round(float(y))), int(round(float(x)))])


def _route_bar_y() -> float:
    return 0.5 * (LAYOUT.bar_top_px + LAYOUT.bar_bottom_px)


def test_the_ego_is_drawn_where_the_record_says_at_the_end_of_the_step() -> None:
    env = SleepCruiseEnv(record_ticks=True, render_mode="rgb_array", traffic={"setting_index": 3})
    env.reset(seed=5)
    for level in (4.0, 7.0):
        env.step([level])
        frame = env.render()
        assert frame.shape == FRAME_SHAPE and frame.dtype == np.uint8
        ticks = env.trip_record().ticks
        s_m, y_m = float(ticks["position_m"][-1]), float(ticks["lateral_offset_m"][-1])
        assert s_m == pytest.approx(env.backend.state.ego[K.E_S])  # the state at the step's end
        L = env.config.vehicle.length_m
        # road view: the ego's body (rear half) at its lateral offset
        yc = LAYOUT.road_y_px(y_m)
        assert _px(frame, LAYOUT.road_x_px(-0.5 * L), yc) == EGO_RGB
        assert _px(frame, LAYOUT.road_x_px(-0.5 * L), yc - 1.2 * LAYOUT.px_per_m) != EGO_RGB
        assert _px(frame, LAYOUT.road_x_px(-1.5 * L), yc) != EGO_RGB  # it is a car, not a band
        # route bar: the ego's marker at its position along the route
        length = env.scenario.route.length_m
        assert _px(frame, LAYOUT.route_x_px(s_m, length), _route_bar_y()) == EGO_RGB
        assert _px(frame, LAYOUT.route_x_px(s_m, length) + 8, _route_bar_y()) != EGO_RGB


def test_traffic_and_signal_phases_are_drawn_from_the_simulation() -> None:
    env = SleepCruiseEnv(render_mode="rgb_array",
                         traffic={"setting_index": 12, "density_veh_per_km": 25.0})
    env.reset(seed=3)
    L, lw = env.config.vehicle.length_m, env.config.vehicle.lane_width_m
    seen_vehicle = seen_signal = False
    for _ in range(20):
        _, _, term, trunc, _ = env.step([6.0])
        frame = env.render()
        ego, veh = env.backend.state.ego, env.backend.state.veh
        s, t = ego[K.E_S], ego[K.E_T]
        active = veh[1:][veh[1:, K.V_ACTIVE] > 0.5]
        fronts = np.concatenate([[s], active[:, K.V_S]])
        for v in active:
            ds = v[K.V_S] - s
            alone = np.sum(np.abs(fronts - v[K.V_S]) < 2.5 * L) == 1
            if -20.0 < ds < 90.0 and alone:
                x, y = LAYOUT.road_x_px(ds - 0.5 * L), LAYOUT.road_y_px(v[K.V_LANE] * lw)
                assert _px(frame, x, y) == TRAFFIC_RGB
                seen_vehicle = True
        a, sig = env.scenario.arrays, env.scenario.signals
        for j in np.flatnonzero((a.jct_s_m > s - 25.0) & (a.jct_s_m < s + 95.0)):
            if CONTROLS[int(a.jct_control[j])] == "signal":
                phase = K.signal_phase(int(j), float(t), sig)
                x = LAYOUT.road_x_px(a.jct_s_m[j] - s)
                assert _px(frame, x, LAYOUT.road_top_px + 14) == PHASE_RGB[phase]
                seen_signal = True
        if term or trunc or (seen_vehicle and seen_signal):
            break
    assert seen_vehicle and seen_signal


def test_frame_indices_sample_trip_time_evenly() -> None:
    t = np.arange(1, 12_001) * 0.01  # 120 s at 100 Hz
    idx = frame_indices(t, fps=10, speedup=20)  # a frame every 2 s of trip time
    assert len(idx) == 60
    want = t[0] + 2.0 * np.arange(60)
    assert np.all(t[idx] <= want + 1e-9) and np.all(t[np.minimum(idx + 1, t.size - 1)] > want)
    with pytest.raises(ValueError, match="fps = 0"):
        frame_indices(t, fps=0, speedup=1)


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory):
    from toolkit.runner import run_comparison

    out = tmp_path_factory.mktemp("show")
    run_comparison(["SLOW=actn:2", "actn:8"], [3], [0], out, env_config=SHORT, workers=1,
                   progress=False)
    return out


def test_record_frames_follow_the_ticks(results_dir) -> None:
    from toolkit.show import find_trip

    record = TripRecord.load(find_trip(results_dir, "SLOW/3/0").stem)
    n, frames = record_frames(record, fps=10, speedup=30)
    idx = frame_indices(record.ticks["time_s"], 10, 30)
    length = record.meta["route_length_m"]
    frames = list(frames)
    assert n == len(frames) == len(idx) > 5
    for k in (0, n // 2, n - 1):
        s_m = record.ticks["position_m"][idx[k]]
        assert _px(frames[k], LAYOUT.route_x_px(s_m, length), _route_bar_y()) == EGO_RGB
        yc = LAYOUT.road_y_px(record.ticks["lateral_offset_m"][idx[k]])
        assert _px(frames[k], LAYOUT.road_x_px(-2.0), yc) == EGO_RGB


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_show_writes_one_frame_per_sampled_tick(results_dir, tmp_path, suffix) -> None:
    import imageio.v2 as imageio
    from typer.testing import CliRunner

    from toolkit.cli import app
    from toolkit.show import find_trip

    out = tmp_path / f"trip{suffix}"
    res = CliRunner().invoke(app, ["show", str(results_dir), "--trip", "actn:8/3/0", "--out",
                                   str(out), "--fps", "10", "--speedup", "20"])
    assert res.exit_code == 0, res.output
    t = TripRecord.load(find_trip(results_dir, "actn:8/3/0").stem).ticks["time_s"]
    expected = int(np.floor((t[-1] - t[0]) / 2.0 + 1e-9)) + 1  # one frame per 2 s of trip
    if suffix == ".mp4":
        reader = imageio.get_reader(out)
        assert reader.count_frames() == expected
        assert reader.get_meta_data()["size"] == (FRAME_SHAPE[1], FRAME_SHAPE[0])
    else:
        import imageio.v3 as iio

        frames = iio.imread(out, index=None)
        assert frames.shape == (expected, FRAME_SHAPE[0] // 2, FRAME_SHAPE[1] // 2, 3)
    assert f"{expected} frames of trip actn:8/3/0" in res.output


def test_show_refuses_unknown_or_ambiguous_trips_and_formats(results_dir, tmp_path) -> None:
    from toolkit.show import find_trip, show

    assert find_trip(results_dir, "actn:2/3/0").name == "SLOW/3/0"  # the spec names it too
    with pytest.raises(ValueError, match=r"(?s)matches several trips.*SLOW/3/0"):
        find_trip(results_dir, "*/3/0")
    with pytest.raises(ValueError, match=r"(?s)matches no saved trip.*actn:8/3/0"):
        find_trip(results_dir, "actn:5/3/0")
    with pytest.raises(ValueError, match=r"--out .*allowed suffixes .mp4, .gif"):
        show(results_dir, "SLOW", tmp_path / "x.avi")
