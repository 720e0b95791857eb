"""Tests of the Town07-like map generator, route planning, map/route files and checkpoint ETAs."""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from envs import map_kinds
from envs.config import ConfigError, make_env_config
from envs.maps.eta import checkpoint_etas
from envs.maps.mapfile import load_map, load_route, routes_equal, save_map, save_route
from envs.maps.planner import (
    LEFT_TURN_RADIUS_M,
    MIN_SEGMENT_M,
    RIGHT_TURN_RADIUS_M,
    STRAIGHT_MAX_TURN_RAD,
    build_route,
    checkpoint_positions_m,
    plan_route,
)
from envs.maps.roadmap import (
    Edge,
    Node,
    RoadMap,
    arc_length_curvature,
    arc_points_xy,
    wrap_angle_rad,
)
from envs.maps.route import CONTROLS, Junction, Route, Segment
from envs.maps.town07 import generate_town07_map
from envs.sim.scenario import build_scenario
from envs.units import MPH_TO_MPS

SEEDS = (0, 7, 123)


def _route(seed: int = 7, length_m: float = 6000.0, spacing_m: float = 300.0) -> Route:
    return plan_route(generate_town07_map(seed), np.random.default_rng(seed), length_m, spacing_m)


# --- map generator ------------------------------------------------------------------------


def test_same_seed_same_map_and_route_different_seed_differs() -> None:
    assert generate_town07_map.__wrapped__(7) == generate_town07_map.__wrapped__(7)
    assert generate_town07_map(7) != generate_town07_map(8)
    a, b = _route(7), _route(7)
    assert routes_equal(a, b)
    c = plan_route(generate_town07_map(7), np.random.default_rng(8), 6000.0, 300.0)
    assert not routes_equal(a, c)


@pytest.mark.parametrize("seed", SEEDS)
def test_town07_statistics(seed: int) -> None:
    m = generate_town07_map(seed)
    assert 25 <= len(m.nodes) <= 37
    lanes = Counter(e.lanes for e in m.edges)
    assert set(lanes) <= {1, 2}
    assert lanes[2] >= 1 and lanes[1] > len(m.edges) / 2
    assert 0.12 <= lanes[2] / len(m.edges) <= 0.28
    allowed = {round(v * MPH_TO_MPS, 9) for v in (25.0, 35.0, 40.0)}
    assert {round(e.speed_limit_mps, 9) for e in m.edges} <= allowed
    controls = Counter(n.control for n in m.nodes)
    assert set(controls) <= set(CONTROLS)
    assert 4 <= controls["signal"] <= 6
    assert controls["stop"] >= 3 and controls["yield"] >= 3
    assert m.is_connected()
    assert all(m.degree(n.id) >= 2 for n in m.nodes)
    assert any(e.bulge_m != 0 for e in m.edges)
    xs = [n.x_m for n in m.nodes]
    ys = [n.y_m for n in m.nodes]
    assert 250 <= max(xs) - min(xs) <= 340 and 330 <= max(ys) - min(ys) <= 420


def test_arc_formulas_against_a_known_circle() -> None:
    # Quarter circle of radius 10: chord 10√2, sagitta 10(1 − cos 45°).
    r = 10.0
    length, kappa = arc_length_curvature(r * math.sqrt(2), r * (1 - math.cos(math.pi / 4)))
    assert length == pytest.approx(r * math.pi / 2, rel=1e-12)
    assert kappa == pytest.approx(1 / r, rel=1e-12)
    assert arc_length_curvature(5.0, 0.0) == (5.0, 0.0)
    with pytest.raises(ValueError):
        arc_length_curvature(10.0, 6.0)


@pytest.mark.parametrize("reverse", [False, True])
def test_edge_geometry_integrates_to_the_far_node(reverse: bool) -> None:
    m = generate_town07_map(7)
    curved = [e for e in m.edges if e.bulge_m != 0][:4]
    assert curved
    for e in curved + [m.edges[0]]:
        length = m.edge_length_m(e)
        kappa = m.edge_curvature_1pm(e, reverse)
        psi0, psi1 = m.edge_headings_rad(e, reverse)
        assert wrap_angle_rad(psi1 - psi0) == pytest.approx(kappa * length, abs=1e-9)
        # Integrate the heading numerically (trapezoid on a fine grid).
        s = np.linspace(0.0, length, 20001)
        psi = psi0 + kappa * s
        a, b = m.node(e.v if reverse else e.u), m.node(e.u if reverse else e.v)
        x = a.x_m + np.trapezoid(np.cos(psi), s)
        y = a.y_m + np.trapezoid(np.sin(psi), s)
        assert math.hypot(x - b.x_m, y - b.y_m) < 1e-4
        assert length >= m.edge_chord_m(e) - 1e-9
        pts = m.edge_polyline(e, 2.0, reverse)
        assert np.allclose(pts[0], (a.x_m, a.y_m)) and np.allclose(pts[-1], (b.x_m, b.y_m))
        # Positive bulge puts the midpoint left of u→v, so travel u→v turns right.
        if e.bulge_m != 0:
            assert np.sign(kappa) == (np.sign(e.bulge_m) if reverse else -np.sign(e.bulge_m))
            mid = arc_points_xy(a.x_m, a.y_m, psi0, kappa, np.array([length / 2]))[0]
            chord_mid = ((a.x_m + b.x_m) / 2, (a.y_m + b.y_m) / 2)
            assert math.dist(mid, chord_mid) == pytest.approx(abs(e.bulge_m), rel=1e-9)


# --- route planning -----------------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("length_m", [6000.0, 1234.5])
def test_planned_route_is_valid_and_exact(seed: int, length_m: float) -> None:
    m = generate_town07_map(seed)
    route = plan_route(m, np.random.default_rng(seed + 100), length_m, 300.0)
    route.validate()
    assert route.length_m == length_m
    assert route.map_name == m.name
    assert min(s.length_m for s in route.segments) >= MIN_SEGMENT_M
    cps = route.checkpoints_m
    assert cps[0] == 0.0 and cps[-1] == length_m
    assert np.allclose(np.diff(cps)[:-1], 300.0)
    assert 150.0 <= np.diff(cps)[-1] < 450.0
    assert len(route.junctions) == sum(s.is_junction_turn for s in route.segments)
    starts = {s.s_start_m: s for s in route.segments}
    for j in route.junctions:
        seg = starts[j.s_m]
        assert seg.is_junction_turn and seg.lanes == 1
        assert j.control == m.node(j.node_id).control
        turn_rad = seg.curvature_1pm * seg.length_m
        if seg is route.segments[-1]:
            continue  # the route may end inside a turn
        if j.maneuver == "left":
            assert turn_rad >= STRAIGHT_MAX_TURN_RAD
            assert seg.length_m == pytest.approx(LEFT_TURN_RADIUS_M * turn_rad)
        elif j.maneuver == "right":
            assert turn_rad <= -STRAIGHT_MAX_TURN_RAD
            assert seg.length_m == pytest.approx(RIGHT_TURN_RADIUS_M * -turn_rad)
        else:
            assert abs(turn_rad) < STRAIGHT_MAX_TURN_RAD
    # The polyline is continuous at about 2 m spacing.
    steps = np.linalg.norm(np.diff(route.polyline_xy_m, axis=0), axis=1)
    assert steps.max() <= 2.0 + 1e-9 and len(route.polyline_xy_m) > length_m / 4


def test_junction_turns_match_the_map_headings() -> None:
    m = generate_town07_map(7)
    route = plan_route(m, np.random.default_rng(3), 3000.0, 300.0)
    segs = route.segments
    edges = {e.id: e for e in m.edges}
    for i, seg in enumerate(segs[1:-2], start=1):
        if not seg.is_junction_turn:
            continue
        e_in, e_out = edges[segs[i - 1].edge_id], edges[segs[i + 1].edge_id]
        node_id = next(j.node_id for j in route.junctions if j.s_m == seg.s_start_m)
        psi_in = m.edge_headings_rad(e_in, reverse=e_in.u == node_id)[1]
        psi_out = m.edge_headings_rad(e_out, reverse=e_out.v == node_id)[0]
        d_psi = wrap_angle_rad(psi_out - psi_in)
        assert abs(seg.curvature_1pm) * seg.length_m == pytest.approx(abs(d_psi), abs=1e-12)
        assert seg.speed_limit_mps == e_in.speed_limit_mps
        assert e_out.id != e_in.id  # no immediate U-turn


def test_checkpoint_positions_merge_a_short_remainder() -> None:
    assert list(checkpoint_positions_m(1000.0, 300.0)) == [0.0, 300.0, 600.0, 1000.0]
    assert list(checkpoint_positions_m(1200.0, 300.0)) == [0.0, 300.0, 600.0, 900.0, 1200.0]
    assert list(checkpoint_positions_m(1100.0, 300.0)) == [0.0, 300.0, 600.0, 900.0, 1100.0]


def test_build_route_uses_config_and_seeds(tmp_path: Path) -> None:
    cfg = make_env_config(route__length_m=2000.0, route__checkpoint_spacing_m=500.0)
    m1, r1 = build_route(cfg, trip_seed=5)
    m2, r2 = build_route(cfg, trip_seed=5)
    _, r3 = build_route(cfg, trip_seed=6)
    assert m1 is m2 and routes_equal(r1, r2) and not routes_equal(r1, r3)
    assert r1.length_m == 2000.0 and len(r1.checkpoints_m) == 5
    fixed = make_env_config(route__route_seed=11, route__length_m=2000.0)
    assert routes_equal(build_route(fixed, 1)[1], build_route(fixed, 2)[1])
    map_path, route_path = tmp_path / "m.json", tmp_path / "r.json"
    save_map(m1, map_path)
    save_route(r3, route_path)
    from_files = make_env_config(
        map__kind="file", map__path=str(map_path), route__path=str(route_path)
    )
    m4, r4 = build_route(from_files, trip_seed=5)
    assert m4 == m1 and routes_equal(r4, r3)



# --- map kinds (envs.map_kinds) -----------------------------------------------------------


def square_map(seed: int) -> RoadMap:
    """A test map kind's builder: a square ring of one-lane roads, (100 + seed) m a side."""
    side_m = 100.0 + seed
    corners = ((0.0, 0.0), (side_m, 0.0), (side_m, side_m), (0.0, side_m))
    nodes = tuple(Node(i, x, y, "stop" if i == 0 else "none") for i, (x, y) in enumerate(corners))
    edges = tuple(Edge(i, i, (i + 1) % 4, 1, 12.0, 0.0) for i in range(4))
    return RoadMap(f"square-{seed}", nodes, edges)


def test_a_map_kind_added_to_the_table_is_accepted_and_built(monkeypatch) -> None:
    row = map_kinds.MapKind(
        name="square", label="test square", results_suffix="-square", help="a test square",
        builder=f"{__name__}:square_map", seeded=True,
    )
    with pytest.raises(ConfigError, match=r"map\.kind = 'square': not a map kind; allowed") as err:
        make_env_config(map__kind="square")
    assert all(repr(name) in str(err.value) for name in map_kinds.MAP_KIND_NAMES)
    monkeypatch.setattr(map_kinds, "MAP_KINDS", (*map_kinds.MAP_KINDS, row))
    monkeypatch.setattr(map_kinds, "MAP_KIND_NAMES", (*map_kinds.MAP_KIND_NAMES, "square"))
    cfg = make_env_config(map__kind="square", map__map_seed=20, route__length_m=1500.0,
                          route__checkpoint_spacing_m=500.0)
    road_map, route = build_route(cfg, trip_seed=3)
    assert road_map == square_map(20) and route.map_name == "square-20"
    assert route.length_m == 1500.0 and len(route.checkpoints_m) == 4
    assert {j.control for j in route.junctions} <= {"stop", "none"}
    assert build_scenario(cfg, 3).road_map == road_map  # a trip runs on it


# --- files --------------------------------------------------------------------------------


def test_map_and_route_files_round_trip(tmp_path: Path) -> None:
    m = generate_town07_map(7)
    save_map(m, tmp_path / "map.json")
    assert load_map(tmp_path / "map.json") == m
    route = _route(7)
    save_route(route, tmp_path / "route.json")
    loaded = load_route(tmp_path / "route.json")
    assert routes_equal(loaded, route)
    assert json.loads((tmp_path / "route.json").read_text())["version"] == 1
    assert not list(tmp_path.glob(".*.tmp"))  # atomic write leaves no temp file


def _corrupt(tmp_path: Path, edit) -> Path:
    save_map(generate_town07_map(7), tmp_path / "good.json")
    data = json.loads((tmp_path / "good.json").read_text())
    edit(data)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    return bad


def _set(path: tuple, value):
    def edit(d):
        for p in path[:-1]:
            d = d[p]
        d[path[-1]] = value

    return edit


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (_set(("edges", 3, "lanes"), 3), ["edges[3].lanes", "3", "1 or 2"]),
        (_set(("nodes", 2, "control"), "roundabout"), ["nodes[2].control", "roundabout"]),
        (lambda d: d["edges"][1].pop("u"), ["edges[1].u", "missing"]),
        (_set(("edges", 0, "v"), 999), ["edges[0].v", "999", "no node"]),
        (_set(("edges", 4, "speed_limit_mps"), -5.0), ["edges[4].speed_limit_mps", "-5.0"]),
        (_set(("edges", 2, "lanes"), "two"), ["edges[2].lanes", "'two'"]),
        (_set(("nodes", 0, "x_m"), None), ["nodes[0].x_m", "None"]),
        (_set(("edges", 0, "speed"), 10), ["edges[0].speed", "unknown field"]),
        (_set(("version",), 99), ["version", "99"]),
        (_set(("edges", 5, "bulge_m"), 1e4), ["edges[5].bulge_m", "10000.0", "chord/2"]),
    ],
)
def test_corrupted_map_file_names_field_and_value(tmp_path: Path, edit, expected) -> None:
    bad = _corrupt(tmp_path, edit)
    with pytest.raises(ValueError) as info:
        load_map(bad)
    for text in expected:
        assert text in str(info.value)


def test_dead_end_map_is_refused_and_mph_limits_are_accepted(tmp_path: Path) -> None:
    path = tmp_path / "tiny.json"
    base = {
        "format": "sleepcruise-map",
        "version": 1,
        "name": "triangle",
        "nodes": [
            {"id": 0, "x_m": 0.0, "y_m": 0.0, "control": "stop"},
            {"id": 1, "x_m": 100.0, "y_m": 0.0, "control": "none"},
            {"id": 2, "x_m": 50.0, "y_m": 80.0, "control": "yield"},
        ],
        "edges": [
            {"id": 0, "u": 0, "v": 1, "lanes": 1, "speed_limit_mph": 25},
            {"id": 1, "u": 1, "v": 2, "lanes": 2, "speed_limit_mps": 15.0, "bulge_m": 5.0},
            {"id": 2, "u": 2, "v": 0, "lanes": 1, "speed_limit_mps": 12.0},
        ],
    }
    path.write_text(json.dumps(base))
    m = load_map(path)
    assert m.edges[0].speed_limit_mps == 25 * MPH_TO_MPS
    route = plan_route(m, np.random.default_rng(0), 800.0, 200.0)
    assert route.length_m == 800.0 and len(route.junctions) >= 3
    base["edges"].pop()
    path.write_text(json.dumps(base))
    with pytest.raises(ValueError, match=r"degree = 1"):
        load_map(path)


def test_corrupted_route_file(tmp_path: Path) -> None:
    save_route(_route(7, 1000.0), tmp_path / "r.json")
    data = json.loads((tmp_path / "r.json").read_text())
    data["segments"][2]["lanes"] = 0
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"segments\[2\]\.lanes = 0"):
        load_route(tmp_path / "bad.json")
    data["segments"][2]["lanes"] = 1
    data["junctions"][0]["maneuver"] = "u-turn"
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"junctions\[0\]\.maneuver = 'u-turn'"):
        load_route(tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_route(tmp_path / "bad.json")


# --- ETA ----------------------------------------------------------------------------------


def _hand_route(segments: list[tuple[float, float, float]], junctions=(), cps=None) -> Route:
    segs, s = [], 0.0
    for length_m, kappa, limit in segments:
        segs.append(Segment(s, length_m, kappa, limit, 1))
        s += length_m
    cps = np.array(cps if cps is not None else [0.0, s])
    return Route(tuple(segs), tuple(junctions), cps)


def test_eta_straight_constant_limit_is_length_over_limit() -> None:
    route = _hand_route([(1000.0, 0.0, 12.5)], cps=[0.0, 250.0, 1000.0])
    eta = checkpoint_etas(route, "posted_limits", 2.0, 1.0)
    assert eta.tolist() == [0.0, 20.0, 80.0]


def test_eta_curve_slows_by_the_analytic_amount() -> None:
    kappa = 1.0 / 50.0  # v_curve = sqrt(2.0 · 50) = 10 m/s < 15 m/s limit
    route = _hand_route([(300.0, 0.0, 15.0), (100.0, -kappa, 15.0), (300.0, 0.0, 15.0)])
    eta = checkpoint_etas(route, "posted_limits", 2.0, 1.0)
    assert eta[-1] == pytest.approx(600.0 / 15.0 + 100.0 / 10.0, rel=1e-12)
    gentle = _hand_route([(300.0, 0.0, 15.0), (100.0, 1e-3, 15.0), (300.0, 0.0, 15.0)])
    assert checkpoint_etas(gentle, "posted_limits", 2.0, 1.0)[-1] == pytest.approx(700 / 15)


def test_eta_stop_adds_wait_and_v_over_a() -> None:
    v, a, wait = 10.0, 1.5, 2.0
    jct = (Junction(400.0, "stop", "straight"), Junction(600.0, "yield", "straight"))
    route = _hand_route([(1000.0, 0.0, v)], junctions=jct, cps=[0.0, 200.0, 1000.0])
    plain = checkpoint_etas(route, "posted_limits", 2.0, wait, a)
    stops = checkpoint_etas(route, "posted_limits_with_stops", 2.0, wait, a)
    assert plain.tolist() == [0.0, 20.0, 100.0]
    assert stops[:2].tolist() == [0.0, 20.0]
    assert stops[2] == pytest.approx(100.0 + wait + v / a, rel=1e-12)
    with pytest.raises(ValueError, match="eta method = 'fastest'"):
        checkpoint_etas(route, "fastest", 2.0, wait)


def test_eta_on_planned_route_is_increasing_and_bounded() -> None:
    route = _route(7)
    eta = checkpoint_etas(route, "posted_limits_with_stops", 2.0, 1.0)
    assert eta.shape == route.checkpoints_m.shape and eta[0] == 0.0
    assert np.all(np.diff(eta) > 0)
    fastest = max(s.speed_limit_mps for s in route.segments)
    assert eta[-1] > route.length_m / fastest


def test_map_helpers_on_a_hand_built_map() -> None:
    m = RoadMap(
        "right triangle",
        (Node(0, 0, 0, "none"), Node(1, 100, 0, "none"), Node(2, 100, 100, "none")),
        (Edge(0, 0, 1, 1, 10.0, 0.0), Edge(1, 1, 2, 1, 10.0, 0.0), Edge(2, 2, 0, 1, 10.0, 0.0)),
    )
    assert m.edge_headings_rad(m.edges[0]) == (0.0, 0.0)
    assert m.edge_headings_rad(m.edges[0], reverse=True) == (math.pi, math.pi)
    route = plan_route(m, np.random.default_rng(1), 500.0, 100.0)
    turns = [s for s in route.segments if s.is_junction_turn]
    assert turns and all(abs(s.curvature_1pm * s.length_m) > math.radians(89) for s in turns)


def test_a_cut_just_past_a_segment_end_leaves_no_tiny_segment() -> None:
    m = generate_town07_map(7)
    full = plan_route(m, np.random.default_rng(5), 3000.0, 300.0)
    boundary_m = full.segments[5].s_end_m
    for extra_m in (0.3, -0.3, 0.0):
        cut = plan_route(m, np.random.default_rng(5), boundary_m + extra_m, 100.0)
        assert cut.length_m == boundary_m + extra_m
        assert min(s.length_m for s in cut.segments) >= MIN_SEGMENT_M
        assert len(cut.segments) == 6
        assert cut.segments[:5] == full.segments[:5]
        assert all(j.s_m < cut.segments[-1].s_end_m for j in cut.junctions)


# --- physical bounds: a posted speed limit in [1, 70] m/s, paths at most 100 km ----------------

SHIPPED_TOWN07 = Path(__file__).resolve().parents[1] / "envs" / "data" / "town07" / "town07.json"


def _write(tmp_path: Path, data: dict, name: str = "bad.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(
    ("field", "value", "expected"),
    [
        ("speed_limit_mps", 1e-300, ["= 1e-300", "below 1 m/s", "[1, 70] m/s"]),
        ("speed_limit_mps", 0.999, ["= 0.999", "[1, 70] m/s"]),
        ("speed_limit_mps", 0.0, ["= 0.0", "[1, 70] m/s"]),
        ("speed_limit_mps", 70.001, ["= 70.001", "[1, 70] m/s"]),
        ("speed_limit_mph", 1e-300, ["= 1e-300", "[2.23694, 156.586] mph"]),
        ("speed_limit_mph", 2.0, ["= 2.0", "[2.23694, 156.586] mph"]),
    ],
)
def test_map_file_speed_limit_outside_posted_range_is_refused(
    tmp_path: Path, field: str, value: float, expected: list[str]
) -> None:
    def edit(d: dict) -> None:
        d["edges"][4].pop("speed_limit_mps")
        d["edges"][4][field] = value

    bad = _corrupt(tmp_path, edit)
    with pytest.raises(ConfigError) as info:
        load_map(bad)
    msg = str(info.value)
    assert len(msg.splitlines()) == 1 and f"map file {str(bad)!r}" in msg
    for text in [f"edges[4].{field}", *expected]:
        assert text in msg, (text, msg)


@pytest.mark.parametrize("limit_mps", [1.0, 70.0])
def test_map_file_speed_limits_at_the_bounds_load(tmp_path: Path, limit_mps: float) -> None:
    bad = _corrupt(tmp_path, _set(("edges", 4, "speed_limit_mps"), limit_mps))
    assert load_map(bad).edges[4].speed_limit_mps == limit_mps


@pytest.mark.parametrize("value", [1e-300, 0.5])
def test_route_file_speed_limit_below_a_walking_pace_is_refused(tmp_path: Path, value) -> None:
    save_route(_route(7, 1000.0), tmp_path / "r.json")
    data = json.loads((tmp_path / "r.json").read_text())
    data["segments"][3]["speed_limit_mps"] = value
    bad = _write(tmp_path, data)
    with pytest.raises(ConfigError) as info:
        load_route(bad)
    msg = str(info.value)
    assert len(msg.splitlines()) == 1 and f"route file {str(bad)!r}" in msg
    assert f"segments[3].speed_limit_mps = {value!r}" in msg and "[1, 70] m/s" in msg


def test_route_at_one_metre_per_second_still_loads(tmp_path: Path) -> None:
    save_route(_route(7, 1000.0), tmp_path / "r.json")
    data = json.loads((tmp_path / "r.json").read_text())
    for seg in data["segments"]:
        seg["speed_limit_mps"] = 1.0
    route = load_route(_write(tmp_path, data))
    assert {s.speed_limit_mps for s in route.segments} == {1.0}


def test_segment_built_in_code_gets_the_same_bound() -> None:
    route = Route((Segment(0.0, 500.0, 0.0, 1e-300, 1),), (), np.array([0.0, 500.0]))
    with pytest.raises(ValueError, match=r"segments\[0\]\.speed_limit_mps = 1e-300: .*\[1, 70\]"):
        route.validate()


def test_lane_map_speed_limit_and_path_length_are_bounded(tmp_path: Path) -> None:
    data = json.loads(SHIPPED_TOWN07.read_text())
    slow = json.loads(json.dumps(data))
    slow["edges"][2]["speed_limit_mps"] = 1e-300
    with pytest.raises(ConfigError) as info:
        load_map(_write(tmp_path, slow, "slow.json"))
    assert "edges[2].speed_limit_mps = 1e-300" in str(info.value)
    assert "[1, 70] m/s" in str(info.value) and "slow.json" in str(info.value)
    long = json.loads(json.dumps(data))
    path = next(p for p in (long["edges"][0]["forward"], long["edges"][0]["backward"]) if p)
    path["pieces"] = [[60_000.0, 0.0], [60_000.0, 0.0]]
    with pytest.raises(ConfigError, match=r"edges\[0\]\.(forward|backward)\.pieces: 120000 m "
                                          r"long in all, allowed at most 100000 m"):
        load_map(_write(tmp_path, long, "long.json"))


GENERATED_SEEDS = (*range(40), 2**31 - 1, 2**63 - 1)


@pytest.mark.parametrize("seed", GENERATED_SEEDS)
def test_every_generated_map_and_its_routes_pass_the_bounds(tmp_path: Path, seed: int) -> None:
    """What the generator makes (and the planner plans on it) loads from a file unchanged."""
    m = generate_town07_map(seed)
    save_map(m, tmp_path / "map.json")
    assert load_map(tmp_path / "map.json") == m
    for length_m, spacing_m in ((6000.0, 300.0), (1234.5, 50.0)):
        route = plan_route(m, np.random.default_rng(seed), length_m, spacing_m)
        save_route(route, tmp_path / "route.json")
        assert routes_equal(load_route(tmp_path / "route.json"), route)


def test_shipped_town07_and_its_routes_pass_the_bounds(tmp_path: Path) -> None:
    from envs.maps.planner import plan_nav_route

    town = load_map(SHIPPED_TOWN07)
    assert min(e.speed_limit_mps for e in town.edges) >= 1.0
    for seed in range(5):
        route = plan_nav_route(town, np.random.default_rng(seed), 6000.0, 300.0)
        save_route(route, tmp_path / "route.json")
        assert routes_equal(load_route(tmp_path / "route.json"), route)
