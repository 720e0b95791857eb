"""OpenDRIVE import: any ``.xodr`` road network → a :class:`envs.maps.lanemap.LaneMap`.

The file is checked as XML first (root ``OpenDRIVE``, every road and junction link naming a
road or junction the file defines, at least one driving lane outside junctions), then parsed by
CARLA's client library (``carla.Map(name, xodr_text)``, no server needed; the optional extra
``pip install sleepcruise[carla]``). CARLA gives the lane topology, lane-centre waypoints with
their headings, junction flags and landmarks; the map is built from those:

- a *node* per OpenDRIVE junction (at the mean of its lane points) and per road end that is not
  a junction (a dead end, or two roads meeting end to end);
- an *edge* per road outside junctions, with a :class:`~envs.maps.lanemap.LanePath` per driving
  direction: the lane nearest the reference line, sampled every ``STEP_M`` along the road
  (with its mean lane width);
- a *turn* per movement through a junction (CARLA's connecting lanes, deduplicated per pair of
  directed edges), its control the strongest landmark on its connecting lanes
  (signal > stop > yield > none: ``1000001`` signal heads, ``206`` stop, ``205`` yield signs).

Curvature comes from CARLA's waypoint headings: between consecutive lane-centre points i and
i+1, κ = wrap(ψ_{i+1} − ψ_i) / |p_{i+1} − p_i| (the chord is the lane-centre arc length to
O(κ²Δs³)), so each piece turns the heading exactly as the lane does. Neighbouring pieces whose
curvatures differ little are merged into their length-weighted mean (heading change kept
exactly; inside a merged piece the heading errs by at most ``MERGE_HEADING_TOL_RAD``). A piece
tighter than the 3 m minimum turn radius (:mod:`envs.limits`) is clipped to it: four right turns
of Town07 (turns 45, 79, 97 and 147 of the shipped map) lose up to 0.18 rad of heading that way.
Speed limits are the roads' ``<type><speed>`` records (mph, km/h or m/s); a road without one gets
``DEFAULT_SPEED_LIMIT_MPS``.

CARLA works in a left-handed frame (y flipped, yaw clockwise); the map is written in
OpenDRIVE's right-handed frame (x east, y north, headings counter-clockwise).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from envs import limits as L
from envs.config import ConfigError, read_text_file
from envs.maps.lanemap import (
    CONTROL_RANK,
    DirectedEdge,
    Landmark,
    LaneMap,
    LanePath,
    Turn,
    validate_lane_map,
)
from envs.maps.roadmap import Edge, Node, wrap_angle_rad

#: Waypoint spacing along lanes (m).
STEP_M = 2.0
#: Neighbouring pieces merge while their curvatures span at most MERGE_TOL_1PM (1/m) and that
#: span times the merged length, which bounds the heading error inside it, is at most
#: MERGE_HEADING_TOL_RAD.
MERGE_TOL_1PM = 2e-4
MERGE_HEADING_TOL_RAD = 0.005
#: Curvatures below this are straight (1/m): numerical noise of a straight lane's headings.
STRAIGHT_TOL_1PM = 1e-6
#: A movement turning the heading by less than this is "straight" (rad).
STRAIGHT_MAX_TURN_RAD = math.radians(30.0)
#: Speed limit of a road the file gives none for (m/s): 50 km/h, the usual urban default.
DEFAULT_SPEED_LIMIT_MPS = 50.0 / 3.6
#: OpenDRIVE signal types → controls (German StVO catalogue, as CARLA's maps use).
SIGNAL_TYPES = {"1000001": "signal", "206": "stop", "205": "yield"}
_SPEED_UNITS = {"mph": 0.44704, "km/h": 1.0 / 3.6, "kmh": 1.0 / 3.6, "m/s": 1.0}
#: Ids of nodes that are not OpenDRIVE junctions start here (junction ids keep their own).
JOINT_NODE_ID0 = 1_000_000


class OpenDriveError(ConfigError):
    """An OpenDRIVE file that cannot be converted; the message names the file and the problem."""


def _carla() -> Any:
    try:
        import carla
    except ImportError:
        raise ImportError(
            "OpenDRIVE import needs CARLA's client library: pip install sleepcruise[carla]"
        ) from None
    return carla


# --------------------------------------------------------------------------------------------
# XML checks (before CARLA sees the file)


@dataclass(frozen=True)
class _XodrFacts:
    road_length_m: dict[int, float]
    road_junction: dict[int, int]  # -1 outside junctions
    road_speed_mps: dict[int, float | None]
    signal_groups: tuple[tuple[int, tuple[int, ...]], ...]


def _fail(path: str, problem: str) -> OpenDriveError:
    return OpenDriveError(f"OpenDRIVE file {path!r}: {problem}")


def _int_attr(el: ET.Element, key: str, path: str, what: str) -> int:
    raw = el.get(key)
    try:
        return int(str(raw))
    except ValueError:
        raise _fail(path, f"{what} has {key}={raw!r}: expected an integer id") from None


def check_xodr(text: str, path: str) -> _XodrFacts:
    """Parse the XML and check what the conversion needs; :class:`OpenDriveError` if not."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as err:
        raise _fail(path, f"not XML ({err})") from None
    if root.tag != "OpenDRIVE":
        raise _fail(path, f"root element is <{root.tag}>: expected <OpenDRIVE>")
    roads = root.findall("road")
    if not roads:
        raise _fail(path, "defines no <road>")
    length: dict[int, float] = {}
    junction_of: dict[int, int] = {}
    speed: dict[int, float | None] = {}
    for r in roads:
        rid = _int_attr(r, "id", path, "a <road>")
        try:
            length[rid] = float(str(r.get("length")))
        except ValueError:
            raise _fail(
                path, f"road {rid} has length={r.get('length')!r}: expected a number"
            ) from None
        junction_of[rid] = (
            _int_attr(r, "junction", path, f"road {rid}") if r.get("junction") else -1
        )
        speed[rid] = _road_speed(r)
    junction_ids = {_int_attr(j, "id", path, "a <junction>") for j in root.findall("junction")}
    for r in roads:
        rid = int(str(r.get("id")))
        for kind in ("predecessor", "successor"):
            link = r.find(f"link/{kind}")
            if link is None:
                continue
            target = _int_attr(link, "elementId", path, f"road {rid}'s {kind}")
            etype = link.get("elementType", "road")
            if etype == "road" and target not in length:
                raise _fail(path, f"road {rid}'s {kind} is road {target}, which is not defined")
            if etype == "junction" and target not in junction_ids:
                raise _fail(path, f"road {rid}'s {kind} is junction {target}, which is not defined")
        if junction_of[rid] != -1 and junction_of[rid] not in junction_ids:
            raise _fail(
                path, f"road {rid} lies in junction {junction_of[rid]}, which is not defined"
            )
    for j in root.findall("junction"):
        jid = j.get("id")
        for c in j.findall("connection"):
            for key in ("incomingRoad", "connectingRoad"):
                what = f"junction {jid}'s connection"
                if c.get(key) is not None and _int_attr(c, key, path, what) not in length:
                    raise _fail(
                        path,
                        f"junction {jid}'s connection names {key} {c.get(key)}, which is "
                        "not defined",
                    )
    drivable = any(
        lane.get("type") == "driving"
        for r in roads
        if junction_of[int(str(r.get("id")))] == -1
        for lane in r.iter("lane")
    )
    if not drivable:
        raise _fail(
            path, "no drivable lanes: no road outside a junction has a lane of type 'driving'"
        )
    groups = []
    for c in root.findall("controller"):
        ids = tuple(int(str(x.get("signalId"))) for x in c.findall("control"))
        groups.append((_int_attr(c, "id", path, "a <controller>"), ids))
    return _XodrFacts(length, junction_of, speed, tuple(sorted(groups)))


def _road_speed(road: ET.Element) -> float | None:
    for sp in road.iter("speed"):
        unit = sp.get("unit", "m/s")
        try:
            v = float(str(sp.get("max")))
        except ValueError:
            continue
        if unit in _SPEED_UNITS and math.isfinite(v) and v > 0:
            return min(v * _SPEED_UNITS[unit], L.SPEED_LIMIT_MAX_MPS)
    return None


# --------------------------------------------------------------------------------------------
# Geometry from CARLA waypoints


def _xy(wp: Any) -> tuple[float, float]:
    loc = wp.transform.location
    return float(loc.x), -float(loc.y)


def _heading_rad(wp: Any) -> float:
    return -math.radians(float(wp.transform.rotation.yaw))


def lane_waypoints(start: Any, stay_on_road: bool) -> list[Any]:
    """Waypoints from ``start`` to its lane's end every STEP_M (end included); with
    ``stay_on_road`` continue through the road's next lane sections (nearest lane first)."""
    out, cur = [start], start
    while True:
        for w in cur.next_until_lane_end(STEP_M):
            last = _xy(out[-1])
            if math.hypot(_xy(w)[0] - last[0], _xy(w)[1] - last[1]) > 1e-3:
                out.append(w)
        if not stay_on_road:
            return out
        nxt = [
            w
            for w in out[-1].next(0.05)
            if w.road_id == start.road_id and w.section_id != out[-1].section_id
        ]
        if not nxt:
            return out
        cur = min(nxt, key=lambda w: abs(w.lane_id))


def path_from_waypoints(wps: list[Any], lanes: int) -> LanePath:
    """Piecewise-constant curvature from waypoint headings (module docstring), merged."""
    pts = [_xy(w) for w in wps]
    psi = [_heading_rad(w) for w in wps]
    raw: list[tuple[float, float]] = []
    for i in range(len(wps) - 1):
        ds = math.hypot(pts[i + 1][0] - pts[i][0], pts[i + 1][1] - pts[i][1])
        if ds < 1e-3:  # a sub-millimetre step (a section joint): no piece of its own
            continue
        kappa = wrap_angle_rad(psi[i + 1] - psi[i]) / ds
        raw.append((ds, 0.0 if abs(kappa) < STRAIGHT_TOL_1PM else kappa))
    width_m = round(sum(float(w.lane_width) for w in wps) / len(wps), 3)
    points = tuple((round(x, 3), round(y, 3)) for x, y in pts)
    return LanePath(_merge(raw), points, lanes, width_m)


def _merge(raw: list[tuple[float, float]]) -> tuple[tuple[float, float], ...]:
    merged: list[list[float]] = []  # [length, heading change, min κ, max κ]
    for ds, k in raw:
        if merged:
            m = merged[-1]
            lo, hi = min(m[2], k), max(m[3], k)
            span = hi - lo
            if (
                span <= MERGE_TOL_1PM
                and span * (m[0] + ds) <= MERGE_HEADING_TOL_RAD
                and (k == 0.0) == (m[2] == 0.0 == m[3])
            ):
                m[0] += ds
                m[1] += ds * k
                m[2], m[3] = lo, hi
                continue
        merged.append([ds, ds * k, k, k])
    out = []
    for length_m, turn_rad, _, _ in merged:
        kappa = turn_rad / length_m
        kappa = max(-L.CURVATURE_MAX_1PM, min(L.CURVATURE_MAX_1PM, kappa))
        out.append((round(length_m, 4), float(f"{kappa:.9g}")))
    return tuple(out)


# --------------------------------------------------------------------------------------------
# Conversion


@dataclass
class _LaneSeg:
    """One topology lane segment: CARLA's (start waypoint, successor starts)."""

    start: Any
    succ: list[tuple[int, int, int]]


def _key(wp: Any) -> tuple[int, int, int]:
    return int(wp.road_id), int(wp.section_id), int(wp.lane_id)


def convert_opendrive(text: str, name: str, path: str = "<text>", source: str = "") -> LaneMap:
    """Convert OpenDRIVE text to a validated :class:`LaneMap` (see the module docstring)."""
    facts = check_xodr(text, path)
    carla = _carla()
    try:
        cmap = carla.Map(name, text)
        topology = cmap.get_topology()
    except RuntimeError as err:
        raise _fail(path, f"CARLA cannot read the road network ({err})") from None
    segs: dict[tuple[int, int, int], _LaneSeg] = {}
    for a, b in topology:
        segs.setdefault(_key(a), _LaneSeg(a, [])).succ.append(_key(b))
    outside = {
        k for k in segs if facts.road_junction.get(k[0], -1) == -1 and not segs[k].start.is_junction
    }
    if not outside:
        raise _fail(path, "no drivable lanes: CARLA finds no driving lane outside junctions")

    def forward(k: tuple[int, int, int]) -> bool:
        return k[2] < 0 if segs[k].start.is_rht else k[2] > 0

    # Directed edges: one per (road, direction) outside junctions.
    by_dir: dict[DirectedEdge, list[tuple[int, int, int]]] = defaultdict(list)
    for k in sorted(outside):
        by_dir[(k[0], forward(k))].append(k)

    def edge_lanes(keys: list[tuple[int, int, int]]) -> int:
        per_section: dict[int, int] = defaultdict(int)
        for k in keys:
            per_section[k[1]] += 1
        return min(2, max(per_section.values()))

    def first_section(keys: list[tuple[int, int, int]], fwd: bool) -> list[tuple[int, int, int]]:
        sections = sorted({k[1] for k in keys})
        s0 = sections[0] if fwd else sections[-1]
        return sorted((k for k in keys if k[1] == s0), key=lambda k: abs(k[2]))

    paths: dict[DirectedEdge, LanePath] = {}
    ends: dict[DirectedEdge, tuple[float, float]] = {}
    starts: dict[DirectedEdge, tuple[float, float]] = {}
    for d, keys in sorted(by_dir.items()):
        wps = lane_waypoints(segs[first_section(keys, d[1])[0]].start, stay_on_road=True)
        if len(wps) < 2:
            continue
        paths[d] = path_from_waypoints(wps, edge_lanes(keys))
        starts[d], ends[d] = _xy(wps[0]), _xy(wps[-1])
    if not paths:
        raise _fail(
            path, "no drivable lanes: every driving lane outside junctions is shorter than 1 cm"
        )

    # Movements: from the last lane segments of a directed edge through junction lanes.
    moves: dict[tuple[DirectedEdge, DirectedEdge], tuple[list[Any], int]] = {}
    for d, keys in sorted(by_dir.items()):
        if d not in paths:
            continue
        for k in keys:
            for nk in segs[k].succ:
                if nk not in segs:
                    continue
                if nk in outside:
                    to = (nk[0], forward(nk))
                    if to != d and to in paths and (d, to) not in moves:
                        moves[(d, to)] = ([], -1)
                    continue
                for chain, to in _through_junction(nk, segs, outside, forward):
                    if to in paths and to != d:
                        old = moves.get((d, to))
                        if old is None or (old[1] != -1 and abs(k[2]) < old[1]):
                            moves[(d, to)] = (chain, abs(k[2]))

    # Nodes: junctions, and joints / dead ends at road ends.
    jpoints: dict[int, list[tuple[float, float]]] = defaultdict(list)
    for k, s in segs.items():
        if k not in outside:
            jpoints[int(s.start.junction_id)].append(_xy(s.start))
    node_at: dict[tuple[int, bool], int] = {}  # (road, at its end?) → node id
    joints: dict[int, list[tuple[float, float]]] = {}
    for (d, to), (chain, _) in sorted(moves.items()):
        if chain:
            jid = int(chain[0].start.junction_id)
            node_at[(d[0], d[1])] = jid
            node_at[(to[0], not to[1])] = jid
    for (d, to), (chain, _) in sorted(moves.items()):
        if not chain:
            a, b = (d[0], d[1]), (to[0], not to[1])
            nid = node_at.get(a, node_at.get(b))
            if nid is None:
                nid = JOINT_NODE_ID0 + len(joints)
                joints[nid] = [ends[d]]
            node_at.setdefault(a, nid)
            node_at.setdefault(b, nid)
    roads = sorted({d[0] for d in paths})
    for rid in roads:
        for at_end in (False, True):
            if (rid, at_end) not in node_at:
                nid = JOINT_NODE_ID0 + len(joints)
                d = (rid, True) if (rid, True) in paths else (rid, False)
                fwd_end = at_end == d[1]
                joints[nid] = [ends[d] if fwd_end else starts[d]]
                node_at[(rid, at_end)] = nid

    landmark_of = _control_landmarks(cmap)
    turns = []
    for (d, to), (chain, _) in sorted(moves.items()):
        node = node_at[(d[0], d[1])]
        if not chain:
            turns.append(Turn(len(turns), node, d, to, "none", "straight", LanePath((), ())))
            continue
        wps: list[Any] = []
        for seg in chain:
            more = lane_waypoints(seg.start, stay_on_road=False)
            wps += more if not wps else more[1:]
        tpath = path_from_waypoints(wps, 1)
        found = sorted(
            {lm for seg in chain for lm in landmark_of.get(_key(seg.start), [])},
            key=lambda x: x[0],
        )
        control = max((SIGNAL_TYPES[t] for _, t in found), key=CONTROL_RANK.get, default="none")
        signal = next((i for i, t in found if SIGNAL_TYPES[t] == "signal"), -1)
        turn_rad = tpath.heading_change_rad
        maneuver = (
            "straight"
            if abs(turn_rad) < STRAIGHT_MAX_TURN_RAD
            else ("left" if turn_rad > 0 else "right")
        )
        if not tpath.pieces:
            tpath = LanePath((), tpath.points_xy_m, 1, tpath.width_m)
        turns.append(
            Turn(
                len(turns),
                node,
                d,
                to,
                control,
                maneuver,
                tpath,
                signal,
                tuple(i for i, _ in found),
            )
        )

    node_ctrl: dict[int, str] = defaultdict(lambda: "none")
    for t in turns:
        if CONTROL_RANK[t.control] > CONTROL_RANK[node_ctrl[t.node]]:
            node_ctrl[t.node] = t.control
    used = sorted({n for n in node_at.values()})
    nodes = []
    for nid in used:
        pts = jpoints[nid] if nid < JOINT_NODE_ID0 and nid in jpoints else joints[nid]
        x = sum(p[0] for p in pts) / len(pts)
        y = sum(p[1] for p in pts) / len(pts)
        nodes.append(Node(nid, round(x, 3), round(y, 3), node_ctrl[nid]))
    edges, epaths = [], []
    for rid in roads:
        fwd, bwd = paths.get((rid, True)), paths.get((rid, False))
        lanes = max(p.lanes for p in (fwd, bwd) if p is not None)
        limit = facts.road_speed_mps.get(rid) or DEFAULT_SPEED_LIMIT_MPS
        edges.append(Edge(rid, node_at[(rid, False)], node_at[(rid, True)], lanes, limit))
        epaths.append((fwd, bwd))
    all_lms = {}
    for lm in cmap.get_all_landmarks():
        if str(lm.type) in SIGNAL_TYPES:
            all_lms[int(lm.id)] = Landmark(int(lm.id), SIGNAL_TYPES[str(lm.type)], str(lm.name))
    lane_map = LaneMap(
        name,
        tuple(nodes),
        tuple(edges),
        paths=tuple(epaths),
        turns=tuple(turns),
        landmarks=tuple(all_lms[i] for i in sorted(all_lms)),
        signal_groups=facts.signal_groups,
        source=source,
    )
    try:
        validate_lane_map(lane_map)
    except ValueError as err:
        raise _fail(path, f"the converted map is not usable: {err}") from None
    return lane_map


def _through_junction(
    key: tuple[int, int, int],
    segs: dict[tuple[int, int, int], _LaneSeg],
    outside: set[tuple[int, int, int]],
    forward: Any,
) -> list[tuple[list[_LaneSeg], DirectedEdge]]:
    """Chains of junction lane segments from ``key`` to a lane outside junctions (depth ≤ 4)."""
    out = []
    todo = [([key], key)]
    while todo:
        chain, k = todo.pop()
        for nk in segs[k].succ:
            if nk in outside:
                out.append(([segs[c] for c in chain], (nk[0], forward(nk))))
            elif nk in segs and len(chain) < 4 and nk not in chain:
                todo.append((chain + [nk], nk))
    return out


def _control_landmarks(cmap: Any) -> dict[tuple[int, int, int], list[tuple[int, str]]]:
    """Control landmarks (signal heads, stop and yield signs) by the lane segments they apply
    to: a landmark on road r with lane validity [a, b] applies to r's lanes a..b."""
    out: dict[tuple[int, int, int], set[tuple[int, str]]] = defaultdict(set)
    for lm in cmap.get_all_landmarks():
        t = str(lm.type)
        if t not in SIGNAL_TYPES:
            continue
        for lo, hi in lm.get_lane_validities():
            for lane in range(min(lo, hi), max(lo, hi) + 1):
                if lane == 0:
                    continue
                wp = cmap.get_waypoint_xodr(int(lm.road_id), lane, float(lm.s))
                if wp is not None:
                    out[_key(wp)].add((int(lm.id), t))
    return {k: sorted(v) for k, v in out.items()}


def import_opendrive(path: str | Path, name: str | None = None) -> LaneMap:
    """Read an OpenDRIVE file and convert it; :class:`OpenDriveError` naming the file if not."""
    p = Path(path)
    text = read_text_file(p, "OpenDRIVE")
    return convert_opendrive(text, name or p.stem.lower(), str(p), source=p.name)
