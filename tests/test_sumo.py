"""The SUMO backend (envs.sim.sumo_backend) and SUMO networks (envs.sim.sumo_net); extra [sumo]."""

from __future__ import annotations

import sys
from pathlib import Path

import libsumo  # the dev extra installs SUMO (extra [sumo]); never skipped
import numpy as np
import pytest

from envs import kernel as K
from envs.config import EnvConfig
from envs.maps.route import CONTROLS, Route, Segment
from envs.sim.numba_backend import NumbaBackend
from envs.sim.scenario import build_scenario
from envs.sim.sumo_backend import SumoBackend
from envs.sim.sumo_net import (
    CONTROL_OF_TYPE,
    SumoError,
    net_summary,
    opendrive_network,
    road_map_network,
    route_corridor_network,
    route_edges_on_map,
    vtype_xml,
)

TICK_NAMES = ("time_s", "position_m", "speed_mps", "accel_long_mps2", "lead_gap_m", "lane")


def _config(length_m: float = 1500.0, density: float = 20.0) -> EnvConfig:
    return EnvConfig.model_validate(
        {"route": {"length_m": length_m}, "traffic": {"density_veh_per_km": density}}
    )


def _drive(backend, seed: int, level: float = 0.5) -> tuple[dict[str, np.ndarray], list]:
    """A whole trip: concatenated ticks and the section results."""
    scenario = backend.reset(seed)
    results, ticks = [], {n: [] for n in TICK_NAMES}
    for _ in range(scenario.route.n_sections):
        r = backend.drive_section(level)
        results.append(r)
        for n in TICK_NAMES:
            ticks[n].append(np.array(r.ticks[n]))
    return {n: np.concatenate(v) for n, v in ticks.items()}, results


def test_trip_is_deterministic_for_its_seed():
    cfg = _config(1000.0)
    a, ra = _drive(SumoBackend(cfg), 7)
    b, rb = _drive(SumoBackend(cfg), 7)
    for n in TICK_NAMES:
        np.testing.assert_array_equal(a[n], b[n], err_msg=n)
    assert [r.ata_s for r in ra] == [r.ata_s for r in rb]
    c, _ = _drive(SumoBackend(cfg), 8)  # another seed, another trip
    same = len(c["time_s"]) == len(a["time_s"]) and np.array_equal(c["speed_mps"], a["speed_mps"])
    assert not same


def test_dense_traffic_no_collisions_no_negative_gaps():
    backend = SumoBackend(_config(1500.0, density=25.0))
    ticks, results = _drive(backend, 3)
    assert sum(r.collisions for r in results) == 0
    assert sum(r.traffic_collisions for r in results) == 0  # SUMO's own collision check
    gap = ticks["lead_gap_m"]
    assert np.isfinite(gap).any(), "the ego never saw a SUMO vehicle ahead"
    assert np.nanmin(gap) > 0.0
    # SUMO's traffic was really there: several vehicles around the ego on average
    assert np.mean(backend.vehicle_counts) > 5.0


def test_ego_stops_at_red_lights_and_stop_lines():
    """No traffic: the ego meets the lights alone. SUMO's lights run the scenario's timings,
    are read back every step, and the ego stops at red (before the line, standing still until
    green) and at stop signs; it crosses on red only when committed at the red's start."""
    cfg = _config(2000.0, density=0.0)
    backend = SumoBackend(cfg)
    ticks, _ = _drive(backend, 4)
    scenario = backend.scenario
    a = scenario.arrays
    t, s, v = ticks["time_s"], ticks["position_m"], ticks["speed_mps"]
    sig = backend._trip.signals  # as read back from SUMO
    b_comf = backend.params_at(0.5).comfort_decel_mps2  # _drive's level
    n_red_stops = 0
    for j, c in enumerate(a.jct_control):
        line = a.jct_s_m[j]
        approach = (s > line - 5.0) & (s <= line)
        if CONTROLS[c] == "stop":
            assert v[approach].min() < 0.3, f"junction {j}: ran the stop sign"
        if CONTROLS[c] != "signal":
            continue
        cycle = sig[j, :3].sum()
        # SUMO switches on its 0.1 s step: each switch may lag the programme by < 0.1 s
        drift = (sig[j, 3] - scenario.signals[j, 3] + cycle / 2) % cycle - cycle / 2
        assert abs(drift) <= 0.1 * 3 * (t[-1] / cycle + 1)
        i = int(np.searchsorted(s, line))  # the tick that crosses the line
        red = np.array([K.signal_phase(j, tk, sig) == 2 for tk in t[:i]], dtype=bool)
        waited = red & (v[:i] == 0.0) & (s[:i] > line - 10.0)
        if waited.any():
            # arrived at red: it stopped before the line and stood there until green
            assert s[:i][waited].max() <= line - K.STOP_MARGIN_M + 0.05
            assert not red[np.argmax(waited) :].all(), f"junction {j}: went on red"
            n_red_stops += 1
        if K.signal_phase(j, t[i], sig) == 2:
            # crossed on red: only when committed at the red's start (kernel.
            # junction_stop_line: it could no longer stop at b), driving through, not creeping
            red_for_s = (t[i] + sig[j, 3]) % cycle - sig[j, 0] - sig[j, 1]
            k = int(np.searchsorted(t, t[i] - red_for_s))
            assert line - s[k] < v[k] ** 2 / (2.0 * b_comf) - 0.5 + v[k] * 0.1
            assert v[i] > 2.0, f"junction {j}: crept over the line on red"
    assert n_red_stops >= 1, "no red light met: pick another seed"
    # the built-in backend meets the same lights the same way
    nb, _ = _drive(NumbaBackend(cfg), 4)
    for j in np.flatnonzero(a.jct_control == CONTROLS.index("signal")):
        i_s = int(np.searchsorted(s, a.jct_s_m[j]))
        i_n = int(np.searchsorted(nb["position_m"], a.jct_s_m[j]))
        assert abs(t[i_s] - nb["time_s"][i_n]) < 1.0


def test_idm_follower_agrees_with_the_projects_idm(tmp_path: Path):
    """A leader slows from 15 to 5 m/s and back; SUMO's IDM follower and the project's
    (kernel.idm_accel, held over the 0.1 s traffic step, as the built-in traffic does) agree
    to 1e-6 m/s and 1e-6 m (observed: identical to rounding)."""
    route = Route(
        segments=(Segment(0.0, 4000.0, 0.0, 20.0, 1),),
        junctions=(),
        checkpoints_m=np.array([0.0, 4000.0]),
    )
    corridor = route_corridor_network(route, tmp_path)
    T, s0, a_max, b, length, v0 = 1.4, 2.0, 1.2, 2.0, 4.5, 20.0
    idm = {
        "carFollowModel": "IDM", "delta": 4, "tau": T, "minGap": s0, "accel": a_max,
        "decel": b, "length": length, "speedDev": 0, "speedFactor": 1, "emergencyDecel": 9,
    }  # fmt: skip
    rou = tmp_path / "t.rou.xml"
    rou.write_text(f'<routes>\n{vtype_xml("idm", idm)}\n<route id="r" edges="r0"/>\n</routes>\n')
    libsumo.start(
        ["sumo", "-n", str(corridor.net), "-r", str(rou), "--step-length", "0.1",
         "--step-method.ballistic", "true", "--no-step-log", "true"]
    )  # fmt: skip
    try:
        libsumo.vehicle.add("L", "r", typeID="idm", departPos="60", departSpeed="15")
        libsumo.vehicle.add("F", "r", typeID="idm", departPos="20", departSpeed="15")
        libsumo.simulationStep()
        libsumo.vehicle.setSpeedMode("L", 0)
        rows = []
        for i in range(900):
            target = 15.0 if i < 200 or i >= 500 else 5.0
            vl = libsumo.vehicle.getSpeed("L")
            libsumo.vehicle.setSpeed("L", vl + float(np.clip(target - vl, -0.2, 0.1)))
            rows.append([libsumo.vehicle.getLanePosition(q) for q in "LF"]
                        + [libsumo.vehicle.getSpeed(q) for q in "LF"])  # fmt: skip
            libsumo.simulationStep()
    finally:
        libsumo.close()
    x = np.array(rows)
    s_f, v_f, own = x[0, 1], x[0, 3], []
    for i in range(len(x)):
        own.append((s_f, v_f))
        acc = K.idm_accel(v_f, v0, x[i, 0] - s_f - length, v_f - x[i, 2], T, s0, a_max, b)
        s_f += v_f * 0.1 + 0.5 * acc * 0.01
        v_f = max(v_f + acc * 0.1, 0.0)
    own = np.array(own)
    assert x[:, 3].max() - x[:, 3].min() > 9.0  # the follower really followed the slow-down
    np.testing.assert_allclose(own[:, 1], x[:, 3], atol=1e-6)
    np.testing.assert_allclose(own[:, 0], x[:, 1], atol=1e-6)


def test_map_network_round_trip(tmp_path: Path):
    """A generated map → SUMO plain XML → netconvert → read back: every road in both
    directions with its length and lanes, every junction's control, the route's edges
    connected in order; and the corridor the backend drives keeps the route's length and
    junction controls."""
    cfg = _config(3000.0)
    scenario = build_scenario(cfg, 2)
    road_map, route = scenario.road_map, scenario.route
    net = net_summary(road_map_network(road_map, tmp_path))
    for e in road_map.edges:
        for d in "fr":
            length, lanes = net["edges"][f"e{e.id}{d}"]
            assert length == pytest.approx(road_map.edge_length_m(e), abs=0.01)
            assert lanes == e.lanes
    for n in road_map.nodes:
        if road_map.degree(n.id) > 1:
            assert CONTROL_OF_TYPE[net["nodes"][f"n{n.id}"]] == n.control
    import sumolib

    sumo_net = sumolib.net.readNet(str(tmp_path / "map.net.xml"))
    edge_ids = route_edges_on_map(road_map, route)
    for e_in, e_out in zip(edge_ids, edge_ids[1:], strict=False):
        assert sumo_net.getEdge(e_out) in sumo_net.getEdge(e_in).getOutgoing()
    full = [s for s in route.segments if not s.is_junction_turn][:-1]
    for seg, eid in zip(full, edge_ids, strict=False):
        assert net["edges"][eid][0] == pytest.approx(seg.length_m, abs=0.01)
    # the corridor
    corridor = route_corridor_network(route, tmp_path)
    cnet = net_summary(corridor.net)
    total = sum(cnet["edges"][e][0] for e in corridor.edge_ids)
    assert total == pytest.approx(route.length_m, abs=0.01 * len(corridor.edge_ids))
    for jct, node in zip(route.junctions, corridor.junction_node, strict=True):
        assert CONTROL_OF_TYPE[cnet["nodes"][node]] == jct.control


def test_carla_town07_opendrive_converts(tmp_path: Path):
    """The shipped Town07 through netconvert --opendrive-files: its 5 signalised junctions
    are SUMO traffic lights, as in the shipped map."""
    from envs.maps.town07 import carla_town07_map

    xodr = Path(__file__).resolve().parents[1] / "envs" / "data" / "town07" / "Town07.xodr"
    net = net_summary(opendrive_network(xodr, tmp_path))
    n_signals = sum(n.control == "signal" for n in carla_town07_map().nodes)
    assert len(net["tls"]) == n_signals == 5


def test_env_runs_a_trip_on_sumo_and_refuses_snapshots():
    from controllers.baselines import FixedLevel
    from controllers.episode import run_episode
    from envs.gym.env import SleepCruiseEnv

    env = SleepCruiseEnv(route={"length_m": 800.0}, sim={"backend": "sumo"})
    assert isinstance(env.backend, SumoBackend)
    ep = run_episode(FixedLevel(5.0), env, seed=1)
    assert ep.truncated or ep.terminated
    sections = ep.record.sections
    assert len(sections) == ep.sections >= 1
    assert (sections["collisions"] == 0).all() and (sections["traffic_collisions"] == 0).all()
    assert np.isfinite(sections["ata_s"]).all()
    env.reset(seed=2)
    with pytest.raises(NotImplementedError, match="saveState"):
        env.backend.snapshot()


def test_without_the_extra_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "libsumo", None)
    with pytest.raises(ImportError, match=r"sleepcruise\[sumo\]"):
        SumoBackend(_config())


def test_sumo_start_failure_surfaces_sumos_message():
    backend = SumoBackend(_config(800.0), sumo_options=("--step-length", "not-a-number"))
    with pytest.raises(SumoError, match="SUMO failed to start"):
        backend.reset(1)


def test_bad_backend_name_is_refused():
    with pytest.raises(ValueError, match="backend"):
        EnvConfig.model_validate({"sim": {"backend": "carla"}})


class _FollowLead:
    """A Python low-level controller (period 0.05 s, not a multiple of SUMO's 0.1 s step):
    a linear gap/speed law behind the lead, cruise at 12 m/s otherwise (m/s²)."""

    compiled = False
    period_s = 0.05

    def __init__(self) -> None:
        self.calls = 0

    def reset(self, *, seed=None) -> None:
        return None

    def command(self, ctx) -> float:
        self.calls += 1
        u = 0.5 * (12.0 - ctx.speed_mps)
        if np.isfinite(ctx.lead_gap_m):
            follow = 0.3 * (ctx.lead_gap_m - 4.0 - 1.8 * ctx.speed_mps) + 0.8 * (
                ctx.lead_speed_mps - ctx.speed_mps
            )
            u = min(u, follow)
        if ctx.stop_s_m.size:
            room = max(float(ctx.stop_s_m[0]) - ctx.position_m - 1.0, 0.1)
            u = min(u, -(ctx.speed_mps**2) / (2.0 * room))
        return float(np.clip(u, -4.0, 1.5))


def test_external_controller_drives_on_sumo_traffic():
    backend = SumoBackend(_config(1000.0, density=25.0))
    backend.reset(5)
    ctl = _FollowLead()
    r = backend.drive_section(0.5, ctl)
    n = len(r.ticks["time_s"])
    assert r.reason == K.STOP_CHECKPOINT and r.collisions == 0
    assert ctl.calls == len(r.decision_times_s) == -(-n // 5)  # one command per 5 ticks
    assert np.isfinite(r.ticks["lead_gap_m"]).any() and np.nanmin(r.ticks["lead_gap_m"]) > 0


def test_carla_town07_trip_on_sumo():
    cfg = EnvConfig.model_validate(
        {
            "map": {"kind": "carla-town07"},
            "route": {"length_m": 800.0},
            "traffic": {"density_veh_per_km": 15.0},
        }
    )
    _, results = _drive(SumoBackend(cfg), 3)
    assert all(r.reason == K.STOP_CHECKPOINT or r.reason == K.STOP_ROUTE_END for r in results)
    assert sum(r.collisions + r.traffic_collisions for r in results) == 0


class _Crawl:
    """A Python low-level controller: 5 m/s, then a 0.5 m/s crawl from 85 m to 110 m (the
    speed of a queue pulling away), as a P law on the speed error (m/s²)."""

    compiled = False
    period_s = 0.1

    def reset(self, *, seed=None) -> None:
        return None

    def command(self, ctx) -> float:
        target = 0.5 if 85.0 < ctx.position_m < 110.0 else 5.0
        return float(np.clip(0.8 * (target - ctx.speed_mps), -1.5, 1.0))


def test_follower_turning_off_sees_the_egos_rear_across_the_junction(tmp_path: Path):
    """Town07 on SUMO had 9 ego collisions in 80 trips, all this one: the ego crossing a
    junction slowly (there: creeping over the line at red, fixed in the kernel), its rear
    still on the edge before the junction, and the vehicle behind it turning off there. With
    the ego placed by ``moveTo`` every step SUMO registered only its front's lane, so that
    follower saw no leader once the ego's front was past the node and drove into its rear;
    SUMO now drives its ego by speed (SumoBackend._drive_ego) and the follower waits."""
    from envs.maps.mapfile import save_route
    from envs.maps.route import Junction

    line = 100.0
    route = Route(
        segments=(Segment(0.0, line, 0.0, 12.0, 1), Segment(line, 300.0, 0.0, 12.0, 1)),
        junctions=(Junction(line, "none", "straight"),),
        checkpoints_m=np.array([0.0, 400.0]),
        polyline_xy_m=np.zeros((2, 2)),
    )
    save_route(route, tmp_path / "route.json")
    cfg = EnvConfig.model_validate(
        {"route": {"path": str(tmp_path / "route.json")}, "traffic": {"density_veh_per_km": 0.0}}
    )

    class WithFollower(SumoBackend):
        """Adds one vehicle behind the ego, 12 s in, that turns off at the junction."""

        f_gaps: list[tuple[float, float]] = []

        def _exchange(self) -> None:
            if "f" not in self._type_of and self.state.ego[K.E_T] >= 12.0:
                libsumo.route.add("turn", ["r0", self.corridor.exit_edge[0]])
                libsumo.vehicle.add(
                    "f", "turn", typeID="d0", depart="now", departPos="5", departSpeed="max"
                )
                self._type_of["f"] = 0
            super()._exchange()
            if "f" in libsumo.vehicle.getIDList() and libsumo.vehicle.getRoadID("f") == "r0":
                gap = self.state.ego[K.E_S] - libsumo.vehicle.getLanePosition("f") - 4.5
                self.f_gaps.append((float(self.state.ego[K.E_S]), gap))

    backend = WithFollower(cfg)
    backend.f_gaps = []
    backend.reset(0)
    r = backend.drive_section(5.0, _Crawl())
    assert r.ticks["position_m"][-1] > line + 100.0
    # the follower caught up and was right behind the ego as the ego's body crossed the node
    crossing = [g for s_ego, g in backend.f_gaps if line < s_ego < line + 4.5]
    assert crossing and min(crossing) < 5.0
    assert r.collisions == 0
