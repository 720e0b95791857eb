"""OpenDRIVE import (envs.maps.opendrive): geometry against analytic arcs, bad files, the CLI."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from envs.maps.lanemap import LaneMap, lane_map_from_dict, lane_map_to_dict
from envs.maps.mapfile import load_map, save_map
from envs.maps.opendrive import STEP_M, OpenDriveError, convert_opendrive, import_opendrive
from envs.maps.planner import plan_nav_route
from envs.units import MPH_TO_MPS
from toolkit import cli

LANE_W_M = 3.5


def _lane(lane_id: int, lane_type: str = "driving") -> str:
    return (
        f'<lane id="{lane_id}" type="{lane_type}" level="false"><link>'
        f'<predecessor id="{lane_id}"/><successor id="{lane_id}"/></link>'
        f'<width sOffset="0" a="{LANE_W_M}" b="0" c="0" d="0"/></lane>'
    )


def _road(rid, x, y, hdg, length, curvature, pred, succ, lane_type="driving", speed_mph=25):
    geom = f'<arc curvature="{curvature}"/>' if curvature else "<line/>"
    link = ""
    if pred is not None:
        link += f'<predecessor elementType="road" elementId="{pred}" contactPoint="end"/>'
    if succ is not None:
        link += f'<successor elementType="road" elementId="{succ}" contactPoint="start"/>'
    return (
        f'<road name="r{rid}" length="{length}" id="{rid}" junction="-1"><link>{link}</link>'
        f'<type s="0" type="town"><speed max="{speed_mph}" unit="mph"/></type>'
        f'<planView><geometry s="0" x="{x}" y="{y}" hdg="{hdg}" length="{length}">{geom}'
        '</geometry></planView><lanes><laneSection s="0">'
        f"<left>{_lane(1, lane_type)}</left>"
        '<center><lane id="0" type="none" level="false"/></center>'
        f"<right>{_lane(-1, lane_type)}</right></laneSection></lanes></road>"
    )


def _xodr(body: str) -> str:
    return (
        '<?xml version="1.0"?><OpenDRIVE><header revMajor="1" revMinor="4" name="t"/>'
        f"{body}</OpenDRIVE>"
    )


def ring_xodr(radius_m: float = 40.0, **kw) -> str:
    """A ring road of two half circles (counter-clockwise reference line), linked end to end."""
    half_m = math.pi * radius_m
    return _xodr(
        _road(0, 0.0, -radius_m, 0.0, half_m, 1.0 / radius_m, 1, 1, **kw)
        + _road(1, 0.0, radius_m, math.pi, half_m, 1.0 / radius_m, 0, 0, **kw)
    )


@pytest.fixture(scope="module")
def ring() -> LaneMap:
    return convert_opendrive(ring_xodr(40.0), "ring")


def test_ring_road_matches_the_analytic_arcs(ring: LaneMap) -> None:
    """Right lane (travel with the reference line, centre 1.75 m outside the 40 m circle):
    κ = 1/41.75, length π·41.75; left lane: κ = −1/38.25 (clockwise), length π·38.25. Curvature
    from the waypoint headings over 2 m chords errs by (κ·Δs)²/24 < 1e-4 relative, the chord
    sum's length by L·(κ·Δs)²/24 < 0.02 m."""
    assert len(ring.nodes) == 2 and len(ring.edges) == 2 and len(ring.turns) == 4
    for fwd, bwd in ring.paths:
        for path, radius_m, sign in ((fwd, 40.0 + LANE_W_M / 2, 1), (bwd, 40.0 - LANE_W_M / 2, -1)):
            assert path is not None and path.lanes == 1 and path.width_m == LANE_W_M
            kappa = np.array([k for _, k in path.pieces])
            np.testing.assert_allclose(kappa, sign / radius_m, rtol=2e-4)
            assert path.length_m == pytest.approx(math.pi * radius_m, abs=0.02)
            assert path.heading_change_rad == pytest.approx(sign * math.pi, abs=1e-3)
            # waypoints every STEP_M of the reference line: STEP_M·r/R along the lane centre
            steps = np.hypot(*np.diff(np.asarray(path.points_xy_m), axis=0).T)
            assert steps[:-1] == pytest.approx(STEP_M * radius_m / 40.0, abs=2e-3)
    for e in ring.edges:
        assert e.speed_limit_mps == pytest.approx(25 * MPH_TO_MPS)
    # roads meeting end to end: movements without a junction, uncontrolled
    assert {t.control for t in ring.turns} == {"none"} and all(
        not t.path.pieces for t in ring.turns
    )


def test_ring_route_drives_round_in_its_direction(ring: LaneMap) -> None:
    route = plan_nav_route(ring, np.random.default_rng(3), 1000.0, 250.0)
    assert route.length_m == pytest.approx(1000.0, abs=1e-9)
    kappa = np.array([s.curvature_1pm for s in route.segments])
    expected = 1 / 41.75 if kappa[0] > 0 else -1 / 38.25  # one direction all the way round
    np.testing.assert_allclose(kappa, expected, rtol=2e-4)
    assert not route.junctions


def test_lane_map_file_round_trip_is_exact(ring: LaneMap, tmp_path: Path) -> None:
    save_map(ring, tmp_path / "ring.json")
    back = load_map(tmp_path / "ring.json")
    assert isinstance(back, LaneMap) and back == ring
    assert lane_map_from_dict(lane_map_to_dict(ring)) == ring


def test_bad_lane_map_field_is_named(ring: LaneMap) -> None:
    d = lane_map_to_dict(ring)
    d["edges"][1]["forward"]["pieces"][0][1] = 0.5
    with pytest.raises(ValueError, match=r"edges\[1\]\.forward\.pieces\[0\] curvature_1pm = 0\.5"):
        lane_map_from_dict(d)
    d = lane_map_to_dict(ring)
    d["turns"][0]["to"] = [7, "forward"]
    with pytest.raises(ValueError, match=r"turns\[0\]\.to = \[7, 'forward'\]"):
        lane_map_from_dict(d)


BAD_FILES = {
    "not XML": ("road network, version 1", "not XML"),
    "not OpenDRIVE": ('<?xml version="1.0"?><roads/>', "root element is <roads>"),
    "no roads": (_xodr(""), "defines no <road>"),
    "missing road": (
        _xodr(_road(0, 0, 0, 0, 50, 0, None, 9)),
        "road 0's successor is road 9, which is not defined",
    ),
    "missing junction": (
        _xodr(_road(0, 0, 0, 0, 50, 0, None, None)).replace(
            "<link></link>", '<link><successor elementType="junction" elementId="4"/></link>'
        ),
        "road 0's successor is junction 4, which is not defined",
    ),
    "junction names a missing road": (
        _xodr(
            _road(0, 0, 0, 0, 50, 0, None, None)
            + '<junction id="3"><connection id="0" incomingRoad="0" connectingRoad="5" '
            'contactPoint="start"/></junction>'
        ),
        "junction 3's connection names connectingRoad 5, which is not defined",
    ),
    "no drivable lanes": (
        _xodr(_road(0, 0, 0, 0, 50, 0, None, None, lane_type="sidewalk")),
        "no drivable lanes",
    ),
    "dead end only": (
        _xodr(_road(0, 0, 0, 0, 50, 0, None, None)),
        "no two directed edges reach each other",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_opendrive_file_gives_one_clear_error(case: str, tmp_path: Path) -> None:
    text, needle = BAD_FILES[case]
    path = tmp_path / "bad.xodr"
    path.write_text(text)
    with pytest.raises(OpenDriveError) as info:
        import_opendrive(path)
    msg = str(info.value)
    assert msg.startswith(f"OpenDRIVE file {str(path)!r}: ") and needle in msg
    r = CliRunner().invoke(
        cli.app, ["maps", "import", str(path), "--out", str(tmp_path / "o.json")]
    )
    assert r.exit_code == 2 and needle in r.output and "Traceback" not in r.output
    assert not (tmp_path / "o.json").exists()


def test_missing_carla_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "carla", None)
    with pytest.raises(ImportError, match=r"pip install sleepcruise\[carla\]"):
        convert_opendrive(ring_xodr(), "ring")


def test_cli_import_writes_a_loadable_map(tmp_path: Path) -> None:
    src = tmp_path / "ring.xodr"
    src.write_text(ring_xodr(30.0))
    r = CliRunner().invoke(cli.app, ["maps", "import", str(src), "--out", str(tmp_path / "m.json")])
    assert r.exit_code == 0, r.output
    assert "2 roads, 4 turns" in r.output
    m = load_map(tmp_path / "m.json")
    assert isinstance(m, LaneMap) and m.name == "ring"


def test_a_converted_map_file_drives_with_map_kind_file(ring: LaneMap, tmp_path: Path) -> None:
    from envs.config import make_env_config
    from envs.maps.planner import build_route

    save_map(ring, tmp_path / "ring.json")
    cfg = make_env_config({"map": {"kind": "file", "path": str(tmp_path / "ring.json")}})
    road_map, route = build_route(cfg, 2)
    assert road_map == ring and route.map_name == "ring"
    assert route.length_m == pytest.approx(6000.0) and not route.junctions
