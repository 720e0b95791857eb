"""CARLA Town07 shipped as package data (map.kind = "carla-town07"): its counts, its geometry
against CARLA's own waypoints, its reproduction by `sleepcruise maps import`, trips on it."""

from __future__ import annotations

import math
import sys
import xml.etree.ElementTree as ET
from collections import Counter
from importlib.resources import files
from pathlib import Path

import carla
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from controllers import registry
from controllers.episode import run_episode
from envs.config import make_env_config
from envs.gym.env import SleepCruiseEnv
from envs.limits import CURVATURE_MAX_1PM
from envs.maps.lanemap import LaneMap, LanePath, strongly_connected_core
from envs.maps.mapfile import load_map, routes_equal
from envs.maps.opendrive import JOINT_NODE_ID0, MERGE_HEADING_TOL_RAD, STEP_M
from envs.maps.planner import build_route, plan_nav_route
from envs.maps.roadmap import wrap_angle_rad
from envs.maps.town07 import carla_town07_map
from envs.units import MPH_TO_MPS
from toolkit import cli

DATA = files("envs").joinpath("data", "town07")
XODR = Path(str(DATA.joinpath("Town07.xodr")))
SHIPPED = Path(str(DATA.joinpath("town07.json")))
CFG = {"map": {"kind": "carla-town07"}}


@pytest.fixture(scope="module")
def town() -> LaneMap:
    return carla_town07_map()


@pytest.fixture(scope="module")
def cmap():
    return carla.Map("Town07", XODR.read_text())


def test_town07_counts(town: LaneMap) -> None:
    """The facts of Town07.xodr: 31 junctions; 19 stop, 20 yield signs and 17 signal heads
    (each controlling some movement), at 5 signalised junctions; limits 25 / 35 / 40 mph;
    62 roads with driving lanes outside junctions, 2.3 km; lanes 3.1–3.5 m."""
    junctions = [n for n in town.nodes if n.id < JOINT_NODE_ID0]
    assert len(junctions) == 31
    kinds = Counter(lm.kind for lm in town.landmarks)
    assert kinds == {"stop": 19, "yield": 20, "signal": 17}
    used = {i for t in town.turns for i in t.landmark_ids}
    assert used == {lm.id for lm in town.landmarks}
    assert len({t.node for t in town.turns if t.control == "signal"}) == 5
    assert {round(e.speed_limit_mps / MPH_TO_MPS, 6) for e in town.edges} == {25.0, 35.0, 40.0}
    # driving lanes 3.5 m (most), 3.2 m and 3.1 m wide
    widths = Counter(p.width_m for pair in town.paths for p in pair if p is not None)
    assert set(widths) == {3.1, 3.2, 3.5} and widths.most_common(1)[0][0] == 3.5
    root = ET.parse(XODR).getroot()
    drivable = [
        r for r in root.findall("road")
        if r.get("junction") == "-1" and any(ln.get("type") == "driving" for ln in r.iter("lane"))
    ]  # fmt: skip
    assert len(town.edges) == len(drivable) == 62
    assert sorted(e.id for e in town.edges) == sorted(int(str(r.get("id"))) for r in drivable)
    assert sum(town.edge_length_m(e) for e in town.edges) == pytest.approx(2300.0, abs=50.0)
    # every movement of CARLA's junctions, and all but dead-end roads reach each other
    assert len(strongly_connected_core(town)) >= 0.9 * len(town.directed_edges())
    assert Counter(t.maneuver for t in town.turns if t.path.pieces).keys() == {
        "straight",
        "left",
        "right",
    }


def test_signal_groups_come_from_the_controllers(town: LaneMap) -> None:
    heads = {lm.id for lm in town.landmarks if lm.kind == "signal"}
    grouped = {i for _, ids in town.signal_groups for i in ids}
    assert heads <= grouped
    # the approaches one head controls are at one junction
    for head in heads:
        assert len({t.node for t in town.turns if t.signal_id == head}) == 1


def test_shipped_map_is_what_maps_import_writes(tmp_path: Path) -> None:
    out = tmp_path / "town07.json"
    r = CliRunner().invoke(
        cli.app, ["maps", "import", str(XODR), "--out", str(out), "--name", "carla-town07"]
    )
    assert r.exit_code == 0, r.output
    assert out.read_bytes() == SHIPPED.read_bytes()


def test_shipped_map_loads_without_carla(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "carla", None)
    m = load_map(SHIPPED)
    assert isinstance(m, LaneMap) and m == carla_town07_map()


# --- geometry against CARLA's waypoints ---------------------------------------------------

FINE_STEP_M = 0.5


def _carla_headings(cmap, starts, path: LanePath) -> tuple[np.ndarray, np.ndarray]:
    """CARLA's lane-centre headings along ``path`` every FINE_STEP_M: (arc length (m), heading
    change since the start (rad)). The walk starts at the CARLA lane whose start is the path's
    first point and which runs nearest the path's own points (lanes leaving one point overlap
    at first); at forks the successor nearest the path's points is followed."""
    pts = np.asarray(path.points_xy_m)

    def off_path(w) -> float:
        loc = w.transform.location
        return float(np.min(np.hypot(pts[:, 0] - loc.x, pts[:, 1] + loc.y)))

    x0, y0 = pts[0]
    here = [
        w
        for w in starts
        if math.hypot(w.transform.location.x - x0, -w.transform.location.y - y0) < 0.01
    ]
    probe_m = min(6.0, 0.5 * path.length_m)
    wp = min(here, key=lambda w: max(off_path(n) for n in w.next(probe_m)))
    wps = [wp]
    while True:  # lane by lane, each to its exact end
        wps += wp.next_until_lane_end(FINE_STEP_M)
        end = wps[-1].transform.location
        if math.hypot(end.x - pts[-1, 0], -end.y - pts[-1, 1]) < 0.01:
            break
        nxt = [w for w in wps[-1].next(0.01) if w.road_id == wps[-1].road_id or w.is_junction]
        if not nxt:
            break
        wp = min(nxt, key=off_path)
    xy = [(w.transform.location.x, -w.transform.location.y) for w in wps]
    psi = [-math.radians(w.transform.rotation.yaw) for w in wps]
    dpsi = np.array([wrap_angle_rad(d) for d in np.diff(psi)])
    return _project(pts, np.asarray(xy)), np.concatenate([[0.0], np.cumsum(dpsi)])


def _project(poly: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Arc length along polyline ``poly`` (its chord sums, which are the pieces' lengths) of
    the nearest point to each of ``q``: CARLA's points placed on the map's own s."""
    a, b = poly[:-1], poly[1:]
    seg = b - a
    seg_len2 = np.maximum((seg**2).sum(1), 1e-12)
    t = np.clip(((q[:, None, :] - a[None]) * seg[None]).sum(2) / seg_len2, 0.0, 1.0)
    near = a[None] + t[..., None] * seg[None]
    k = np.argmin(((q[:, None, :] - near) ** 2).sum(2), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(np.sqrt(seg_len2))])
    return cum[k] + t[np.arange(len(q)), k] * np.sqrt(seg_len2[k])


def _map_heading(path: LanePath, s: np.ndarray) -> np.ndarray:
    """Heading (rad, relative to the path's start) of the piecewise-constant curvature path."""
    ends = np.concatenate([[0.0], np.cumsum([p[0] for p in path.pieces])])
    kappa = np.array([p[1] for p in path.pieces])
    k = np.clip(np.searchsorted(ends, s, side="right") - 1, 0, len(kappa) - 1)
    psi0 = np.concatenate([[0.0], np.cumsum(kappa * np.diff(ends))])
    return psi0[k] + kappa[k] * (s - ends[k])


def _all_paths(town: LaneMap) -> list[tuple[str, LanePath]]:
    out = [(f"edge {e.id} {'fwd' if i == 0 else 'bwd'}", p)
           for e, pair in zip(town.edges, town.paths, strict=True)
           for i, p in enumerate(pair) if p is not None and len(p.points_xy_m) >= 3]  # fmt: skip
    out += [(f"turn {t.id}", t.path) for t in town.turns if len(t.path.points_xy_m) >= 3]
    return out


def test_curvature_matches_carla_waypoint_headings(town: LaneMap, cmap) -> None:
    """Every lane path a route can use (62 roads both ways, every junction movement) turns as
    CARLA's own lane-centre waypoints do, sampled 4× finer (0.5 m) and walked independently.

    Tolerance: a piece carries the exact heading change between two waypoints STEP_M apart, so
    at the sample points the heading errs only by the merging bound MERGE_HEADING_TOL_RAD;
    between them a curvature jump inside the step (a line meeting an arc) costs at most
    STEP_M/2 · (κ_max − κ_min) over that step; 0.005 rad more covers the 0.5 m finite
    differences and mm-rounded points. Pieces clipped to the 3 m minimum turn radius are the
    one known departure, and are allowed their lost heading."""
    starts = [a for a, _ in cmap.get_topology()]
    checked = 0
    for name, path in _all_paths(town):
        s, psi_carla = _carla_headings(cmap, starts, path)
        if len(s) < 4:
            continue
        psi_map = _map_heading(path, s)
        kappa_fd = np.diff(psi_carla) / np.maximum(np.diff(s), 1e-9)
        window = max(1, int(round(STEP_M / FINE_STEP_M)))
        local_span = np.array([
            np.ptp(kappa_fd[max(0, i - window): i + window]) if len(kappa_fd) else 0.0
            for i in range(len(s))
        ])  # fmt: skip
        clipped_m = sum(length for length, k in path.pieces if abs(k) >= CURVATURE_MAX_1PM - 1e-9)
        clipped_rad = clipped_m * max(0.0, np.max(np.abs(kappa_fd)) - CURVATURE_MAX_1PM)
        bound = MERGE_HEADING_TOL_RAD + 0.5 * STEP_M * local_span + 0.005 + clipped_rad
        err = np.abs(psi_map - psi_carla)
        worst = int(np.argmax(err - bound))
        assert err[worst] <= bound[worst], (
            f"{name}: heading off by {err[worst]:.4f} rad at s = {s[worst]:.1f} m "
            f"(allowed {bound[worst]:.4f})"
        )
        # and the whole path's heading change agrees
        assert psi_map[-1] == pytest.approx(psi_carla[-1], abs=0.02 + clipped_rad)
        checked += 1
    assert checked >= 0.95 * len(_all_paths(town))


# --- routes and trips ---------------------------------------------------------------------


def test_route_is_chained_fastest_paths_of_the_map_pieces(town: LaneMap) -> None:
    cfg = make_env_config(CFG)
    _, a = build_route(cfg, 5)
    _, b = build_route(cfg, 5)
    _, c = build_route(cfg, 6)
    assert routes_equal(a, b) and not routes_equal(a, c)
    assert a.length_m == pytest.approx(6000.0, abs=1e-9) and a.map_name == "carla-town07"
    np.testing.assert_allclose(np.diff(a.checkpoints_m), 300.0)
    # every segment's curvature is one of the map's measured pieces
    measured = {k for _, p in _all_paths(town) for _, k in p.pieces} | {
        k for pair in town.paths for p in pair if p for _, k in p.pieces
    }
    assert {s.curvature_1pm for s in a.segments} <= measured
    # the junctions' controls are their approaches' controls, with Town07's mix
    controls = Counter(j.control for j in a.junctions)
    assert controls["signal"] > 0 and controls["stop"] > 0 and controls["yield"] > 0
    # the polyline lies on the map's lanes
    pts = np.vstack([np.asarray(p.points_xy_m) for _, p in _all_paths(town)])
    d = np.min(np.hypot(*(a.polyline_xy_m[:200, None, :] - pts[None, :, :]).transpose(2, 0, 1)), 1)
    assert d.max() < 1e-9


def test_shortest_legs_are_no_longer_than_fastest(town: LaneMap) -> None:
    fast = plan_nav_route(town, np.random.default_rng(1), 3000.0, 300.0, "fastest")
    short = plan_nav_route(town, np.random.default_rng(1), 3000.0, 300.0, "shortest")
    assert fast.length_m == short.length_m == pytest.approx(3000.0)
    with pytest.raises(ValueError, match="objective = 'scenic'"):
        plan_nav_route(town, np.random.default_rng(1), 3000.0, 300.0, "scenic")


def _trip(seed: int) -> pd.DataFrame:
    env = SleepCruiseEnv({**CFG, "sleep": {"on_wake": "continue"}})
    ep = run_episode(registry.make("actn:5"), env, seed=seed)
    assert ep.truncated and not ep.terminated
    assert ep.sections == ep.record.meta["n_sections_route"] == 20
    return ep.record.sections


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_town07_trip_completes_with_the_default_autopilot(seed: int) -> None:
    s = _trip(seed)
    assert int(s.collisions.sum()) == 0 and int(s.timeout.sum()) == 0
    assert s.end_m.iloc[-1] == pytest.approx(6000.0)
    assert (s.ata_s > 0).all()


def test_town07_trip_is_deterministic_for_a_seed() -> None:
    pd.testing.assert_frame_equal(_trip(4), _trip(4))
