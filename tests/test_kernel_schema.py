"""Kernel data by name: the tick schema is defined once, and context() perceives as the kernel."""

import numpy as np
import pytest

from envs import kernel as K
from envs import schema
from envs.config import make_env_config
from envs.gym import record
from envs.gym.env import SleepCruiseEnv
from envs.maps.mapfile import save_route
from envs.maps.route import Route, Segment
from envs.sim.numba_backend import NumbaBackend


class RecordingCommand:
    """A seat controller that holds zero acceleration and keeps every context it saw."""

    compiled = False

    def __init__(self, period_s: float = 0.1) -> None:
        self.period_s = period_s
        self.contexts = []

    def reset(self, *, seed=None) -> None:
        self.contexts.clear()

    def command(self, ctx) -> float:
        self.contexts.append(ctx)
        return 0.0


def test_tick_schema_is_defined_once():
    names = schema.KERNEL_TICK_FIELDS
    assert len(set(names)) == len(names) == K.N_OUT
    # every output column constant of the kernel is the schema's column of a named field
    columns = {v for k, v in vars(K).items() if k.startswith("O_")}
    assert columns <= set(range(K.N_OUT))
    assert K.O_WTRUE_X + 2 < K.N_OUT  # the per-axis wrist columns x, y, z
    for name, col in schema.TICK_COLUMN.items():
        assert names[col] == name
    assert set(schema.UNRECORDED_TICK_FIELDS) <= set(names)
    assert record.TICK_FIELDS is schema.TICK_FIELDS
    assert schema.TICK_FIELDS == schema.RECORDED_KERNEL_TICK_FIELDS + schema.ENV_TICK_FIELDS
    assert len(set(schema.TICK_FIELDS)) == len(schema.TICK_FIELDS)
    # the names analysis reads keep their spelling
    for name in (
        "time_s",
        "speed_mps",
        "accel_long_mps2",
        "wrist_true_mps2",
        "wrist_sensed_mps2",
        "level",
        "section",
    ):
        assert name in schema.TICK_FIELDS


def test_state_and_globals_columns_follow_their_name_tuples():
    for fields, table, n in (
        (K.EGO_FIELDS, K.EGO, K.N_EGO),
        (K.VEHICLE_FIELDS, K.VEH, K.N_VEH_FIELDS),
    ):
        assert len(set(fields)) == len(fields) == n
        assert [table[f] for f in fields] == list(range(n))
    assert K.GLOBALS_DTYPE.names == K.GLOBAL_FIELDS
    b = NumbaBackend(make_env_config(route={"length_m": 900.0}))
    b.reset(0)
    assert b._g["dt_s"] == b.config.sim.dt_s
    assert b._g["lookahead_m"] == b.config.autopilot.lookahead_m


def test_section_ticks_and_record_by_name():
    env = SleepCruiseEnv(
        {"route": {"length_m": 900.0}}, record_ticks=True, sleep={"threshold_mps2": 50.0}
    )
    env.reset(seed=3)
    backend = env.backend
    ends = []
    done = False
    while not done:
        res_before = backend.state.section
        *_, term, trunc, info = env.step([6.0])
        done = term or trunc
        ego = backend.state.ego
        ends.append((res_before, ego[K.E_S], ego[K.E_T], ego[K.E_V]))
    rec = env.trip_record()
    assert list(rec.ticks) == list(schema.TICK_FIELDS)
    n = len(rec.ticks["time_s"])
    assert all(len(v) == n for v in rec.ticks.values())
    # the ego's recorded last tick of each section is the backend's state at the section's end
    for i, s_m, t_s, v_mps in ends:
        last = np.flatnonzero(rec.ticks["section"] == i)[-1]
        assert rec.ticks["position_m"][last] == s_m
        assert rec.ticks["time_s"][last] == t_s
        assert rec.ticks["speed_mps"][last] == v_mps
        assert s_m >= rec.sections["end_m"].iloc[i] or rec.sections["timeout"].iloc[i]
    assert np.all(np.diff(rec.ticks["time_s"]) > 0)


def test_backend_hands_ticks_over_by_name():
    b = NumbaBackend(make_env_config(route={"length_m": 900.0}))
    b.reset(1)
    res = b.drive_section(5.0)
    assert tuple(res.ticks) == schema.KERNEL_TICK_FIELDS
    assert res.ticks.n_ticks == len(res.ticks["time_s"]) > 0
    assert res.ticks["position_m"][-1] == b.state.ego[K.E_S]
    assert set(np.unique(res.ticks["turn_signal"])) <= {0.0, 1.0}


def _two_lane_route(tmp_path) -> str:
    """2 lanes for 400 m, then 1 lane; no junctions."""
    route = Route(
        segments=(Segment(0.0, 400.0, 0.0, 20.0, 2), Segment(400.0, 1600.0, 0.0, 20.0, 1)),
        junctions=(),
        checkpoints_m=np.array([0.0, 1000.0, 2000.0]),
        polyline_xy_m=np.zeros((2, 2)),
    )
    path = tmp_path / "route.json"
    save_route(route, path)
    return str(path)


def _backend(tmp_path) -> NumbaBackend:
    cfg = make_env_config(
        route={"path": _two_lane_route(tmp_path)},
        traffic={"density_veh_per_km": 0.0, "max_vehicles": 4},
    )
    b = NumbaBackend(cfg)
    b.reset(0)
    return b


def _place(b: NumbaBackend, row: int, s_m: float, lane: float, v_mps: float) -> None:
    veh = b.state.veh
    veh[row, [K.V_ACTIVE, K.V_S, K.V_LANE, K.V_V, K.V_V0F]] = (1.0, s_m, lane, v_mps, 1.0)
    veh[row, [K.V_T, K.V_S0, K.V_AMAX, K.V_B]] = (1.5, 2.0, 1.0, 2.0)


def _kernel_view(b: NumbaBackend, level: float):
    """(lead row, gap, lead speed, stop line) as the kernel's perception sees them now."""
    veh = b.state.veh
    order, rank = b._order.copy(), b._rank.copy()
    n = K.rebuild_order(veh, order, rank)
    params = b.params_at(level).as_array()
    _, *view = K.perceive_on(
        veh, order, rank, n, b.state.ego, params, b._g, b.scenario.arrays, b._trip
    )
    return view


@pytest.mark.parametrize("gap_m", [80.0, 260.0])
def test_context_lead_is_the_kernels(tmp_path, gap_m):
    """A lead beyond the lookahead is seen by neither the kernel nor context()."""
    b = _backend(tmp_path)
    look = b.config.autopilot.lookahead_m
    length = b.config.vehicle.length_m
    _place(b, 1, gap_m + length, 0.0, 8.0)
    ctx = b.context(5.0)
    _, k_gap, k_v, _ = _kernel_view(b, 5.0)
    if gap_m > look:
        assert np.isinf(ctx.lead_gap_m) and k_gap >= K.INF * 0.5
    else:
        assert ctx.lead_gap_m == pytest.approx(gap_m) == k_gap
        assert ctx.lead_speed_mps == k_v == 8.0
    # the compiled loop writes what it perceived at its first tick: the same gap
    ctl = RecordingCommand()
    res = b.drive_section(5.0, ctl)
    first = ctl.contexts[0]
    tick_gap = res.ticks["lead_gap_m"][0]
    assert (np.isinf(first.lead_gap_m) and np.isinf(tick_gap)) or first.lead_gap_m == tick_gap


@pytest.mark.parametrize(("s_m", "seen"), [(150.0, False), (250.0, True)])
def test_context_lane_end_is_the_kernels(tmp_path, s_m, seen):
    """In the left lane the lane's end is a stop line once within the kernel's horizon."""
    b = _backend(tmp_path)
    ego = b.state.ego
    ego[K.E_S] = s_m
    ego[K.E_V] = 10.0
    ego[K.E_LANE] = 1.0
    b.state.veh[0, K.V_LANE] = 1.0
    b.state.veh[0, K.V_S] = s_m
    ctx = b.context(5.0)
    *_, stop_line = _kernel_view(b, 5.0)
    if seen:
        assert list(ctx.stop_s_m) == [stop_line] == [400.0]
    else:
        assert len(ctx.stop_s_m) == 0 and stop_line >= K.INF * 0.5
