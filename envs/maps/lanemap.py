"""Lane-level road maps (map format version 2): real road geometry and per-approach controls.

A :class:`LaneMap` is a :class:`envs.maps.roadmap.RoadMap` whose edges carry their measured
geometry instead of one circular arc: each driving direction of an edge is a :class:`LanePath`
(piecewise-constant curvature pieces and the lane-centre points they came from), and the
junctions carry :class:`Turn` s, the allowed movements from one directed edge to another, each
with its own path, the control of its approach (stop / yield / signal / none) and the signal
head that controls it. :mod:`envs.maps.opendrive` builds one from an OpenDRIVE file; the Town07
map ships as package data (:func:`envs.maps.town07.carla_town07_map`). Routes on a lane map are
planned by :func:`envs.maps.planner.plan_nav_route` along allowed turns only.

File form (``{"format": "sleepcruise-map", "version": 2, ...}``), read by
:func:`envs.maps.mapfile.load_map` like a version-1 map::

    nodes:  [{"id", "x_m", "y_m", "control"}]           control: the strongest of its approaches
    edges:  [{"id", "u", "v", "lanes", "speed_limit_mps",
              "forward": PATH | null, "backward": PATH | null}]   forward = travel u → v
    turns:  [{"id", "node", "from": [edge, "forward"|"backward"], "to": [edge, dir],
              "control", "maneuver", "signal_id", "landmark_ids", "width_m", "pieces",
              "points_xy_m"}]
    landmarks:     [{"id", "kind": "stop"|"yield"|"signal", "name"}]
    signal_groups: [{"id", "signal_ids"}]                 signal heads switched together
    PATH:   {"lanes", "width_m", "pieces": [[length_m, curvature_1pm], ...],
             "points_xy_m": [[x, y], ...]}

A turn with no pieces joins two roads that meet end to end (no junction). Units: metres,
1/m (positive = left), m/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from envs import limits as L
from envs.maps.roadmap import Edge, Node, RoadMap, validate_nodes
from envs.maps.route import CONTROLS, MANEUVERS, check_speed_limit

LANE_MAP_VERSION = 2
DIRECTIONS = ("forward", "backward")
#: Widest lane a map may give (m): well above any road's (3–3.75 m typical).
MAX_LANE_WIDTH_M = 10.0
LANDMARK_KINDS = ("stop", "yield", "signal")
#: Precedence of approach controls: a movement with a signal and a sign obeys the signal.
CONTROL_RANK = {"none": 0, "yield": 1, "stop": 2, "signal": 3}

#: A directed edge: (edge id, travels u → v).
DirectedEdge = tuple[int, bool]


@dataclass(frozen=True)
class LanePath:
    """A driven path: ``pieces`` of (length_m, curvature_1pm), its lane-centre points (m), its
    lanes per direction and its mean lane width (m; 0 where unknown)."""

    pieces: tuple[tuple[float, float], ...]
    points_xy_m: tuple[tuple[float, float], ...]
    lanes: int = 1
    width_m: float = 0.0

    @property
    def length_m(self) -> float:
        return float(sum(p[0] for p in self.pieces))

    @property
    def heading_change_rad(self) -> float:
        """Total heading change κ·length summed over the pieces (rad, positive = left)."""
        return float(sum(p[0] * p[1] for p in self.pieces))


@dataclass(frozen=True)
class Turn:
    """A movement through node ``node`` from one directed edge to another."""

    id: int
    node: int
    from_edge: DirectedEdge
    to_edge: DirectedEdge
    control: str
    maneuver: str
    path: LanePath
    signal_id: int = -1
    landmark_ids: tuple[int, ...] = ()


@dataclass(frozen=True)
class Landmark:
    """A traffic sign or signal head that controls some approaches."""

    id: int
    kind: str
    name: str


@dataclass(frozen=True)
class LaneMap(RoadMap):
    """A road map with measured lane geometry, allowed turns and per-approach controls."""

    paths: tuple[tuple[LanePath | None, LanePath | None], ...] = ()  # per edge: (fwd, bwd)
    turns: tuple[Turn, ...] = ()
    landmarks: tuple[Landmark, ...] = ()
    signal_groups: tuple[tuple[int, tuple[int, ...]], ...] = ()
    source: str = ""

    @cached_property
    def _edge_index(self) -> dict[int, int]:
        return {e.id: i for i, e in enumerate(self.edges)}

    def edge_by_id(self, edge_id: int) -> Edge:
        return self.edges[self._edge_index[edge_id]]

    def lane_path(self, directed: DirectedEdge) -> LanePath | None:
        """The path of a directed edge (None where that direction has no driving lane)."""
        fwd, bwd = self.paths[self._edge_index[directed[0]]]
        return fwd if directed[1] else bwd

    @cached_property
    def turns_from(self) -> dict[DirectedEdge, tuple[Turn, ...]]:
        out: dict[DirectedEdge, list[Turn]] = {}
        for t in self.turns:
            out.setdefault(t.from_edge, []).append(t)
        return {k: tuple(v) for k, v in out.items()}

    def directed_edges(self) -> list[DirectedEdge]:
        """Every directed edge with a driving lane, in edge order (forward first)."""
        out = []
        for e, (fwd, bwd) in zip(self.edges, self.paths, strict=True):
            if fwd is not None:
                out.append((e.id, True))
            if bwd is not None:
                out.append((e.id, False))
        return out

    def edge_length_m(self, edge: Edge) -> float:
        fwd, bwd = self.paths[self._edge_index[edge.id]]
        return (fwd or bwd).length_m  # type: ignore[union-attr]

    def edge_polyline(
        self, edge: Edge, step_m: float, reverse: bool = False, upto_m: float | None = None
    ) -> np.ndarray:
        """The measured lane-centre points of the edge (``step_m`` is ignored: the points are
        the map's own); ``upto_m`` cuts the polyline that far along."""
        path = self.lane_path((edge.id, not reverse)) or self.lane_path((edge.id, reverse))
        pts = np.asarray(path.points_xy_m, dtype=float)  # type: ignore[union-attr]
        if upto_m is None:
            return pts
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        return pts[: max(2, int(np.searchsorted(s, upto_m, side="right")))]


# --------------------------------------------------------------------------------------------
# Validation


def _check_path(path: LanePath, where: str) -> None:
    if path.lanes not in (1, 2):
        raise ValueError(f"{where}.lanes = {path.lanes}: allowed 1 or 2 (lanes per direction)")
    if not (math.isfinite(path.width_m) and 0.0 <= path.width_m <= MAX_LANE_WIDTH_M):
        raise ValueError(f"{where}.width_m = {path.width_m}: allowed [0, {MAX_LANE_WIDTH_M:g}] m")
    for k, (length_m, kappa) in enumerate(path.pieces):
        w = f"{where}.pieces[{k}]"
        if not (math.isfinite(length_m) and 0.0 < length_m <= L.ROUTE_LENGTH_MAX_M):
            raise ValueError(f"{w} length_m = {length_m}: allowed (0, {L.ROUTE_LENGTH_MAX_M:g}] m")
        if not (math.isfinite(kappa) and abs(kappa) <= L.CURVATURE_MAX_1PM):
            raise ValueError(
                f"{w} curvature_1pm = {kappa}: allowed |curvature| <= "
                f"{L.CURVATURE_MAX_1PM:.6g} 1/m (turn radius >= {L.MIN_TURN_RADIUS_M:g} m)"
            )
    if path.length_m > L.ROUTE_LENGTH_MAX_M:
        raise ValueError(
            f"{where}.pieces: {path.length_m:.6g} m long in all, allowed at most "
            f"{L.ROUTE_LENGTH_MAX_M:g} m (the longest route)"
        )
    for k, (x, y) in enumerate(path.points_xy_m):
        if not (math.isfinite(x) and math.isfinite(y) and max(abs(x), abs(y)) <= L.MAP_COORD_MAX_M):
            raise ValueError(
                f"{where}.points_xy_m[{k}] = [{x}, {y}]: allowed finite numbers in "
                f"[-{L.MAP_COORD_MAX_M:g}, {L.MAP_COORD_MAX_M:g}] m"
            )


def validate_lane_map(lane_map: LaneMap) -> None:
    """Raise ValueError naming the field, value and what is allowed if the map is unusable.

    Nodes and edges get the bounds of :func:`envs.maps.roadmap.validate_road_map` (ids, coordinates,
    lanes, speed limits in [1, 70] m/s); paths get pieces of curvature ≤ 1/3 m⁻¹, at most 100 km
    long in all, and points within the map's coordinates; every edge has a driving path in at
    least one direction, every edge path has pieces, turns join existing directed edges at the
    node they share, and some directed edges form a strongly connected set (so routes can be
    chained forever).
    """
    if len(lane_map.nodes) < 2:
        raise ValueError(f"nodes: {len(lane_map.nodes)} node(s), a map needs at least 2")
    if not lane_map.edges:
        raise ValueError("edges: empty, a map needs at least one edge")
    if len(lane_map.nodes) > L.MAX_MAP_NODES or len(lane_map.edges) > L.MAX_MAP_EDGES:
        raise ValueError(
            f"nodes/edges: {len(lane_map.nodes)}/{len(lane_map.edges)}, allowed at most "
            f"{L.MAX_MAP_NODES}/{L.MAX_MAP_EDGES}"
        )
    ids = validate_nodes(lane_map.nodes)
    if len(lane_map.paths) != len(lane_map.edges):
        raise ValueError(f"paths: {len(lane_map.paths)} entries for {len(lane_map.edges)} edges")
    edge_ids: set[int] = set()
    for i, (e, (fwd, bwd)) in enumerate(zip(lane_map.edges, lane_map.paths, strict=True)):
        w = f"edges[{i}]"
        if e.id in edge_ids:
            raise ValueError(f"{w}.id = {e.id}: duplicate edge id")
        edge_ids.add(e.id)
        for end in ("u", "v"):
            if getattr(e, end) not in ids:
                raise ValueError(f"{w}.{end} = {getattr(e, end)}: no node with this id")
        if e.lanes not in (1, 2):
            raise ValueError(f"{w}.lanes = {e.lanes}: allowed 1 or 2")
        check_speed_limit(e.speed_limit_mps, f"{w}.speed_limit_mps")
        if fwd is None and bwd is None:
            raise ValueError(f"{w}: neither 'forward' nor 'backward' has a path; give one")
        for name, p in (("forward", fwd), ("backward", bwd)):
            if p is not None:
                if not p.pieces:
                    raise ValueError(f"{w}.{name}.pieces: empty, a driving path needs pieces")
                _check_path(p, f"{w}.{name}")
    directed = set(lane_map.directed_edges())
    for i, t in enumerate(lane_map.turns):
        w = f"turns[{i}]"
        if t.node not in ids:
            raise ValueError(f"{w}.node = {t.node}: no node with this id")
        for name, d in (("from", t.from_edge), ("to", t.to_edge)):
            if d not in directed:
                raise ValueError(
                    f"{w}.{name} = [{d[0]}, {DIRECTIONS[0 if d[1] else 1]!r}]: no edge with a "
                    "driving path in this direction"
                )
        e_in, e_out = lane_map.edge_by_id(t.from_edge[0]), lane_map.edge_by_id(t.to_edge[0])
        if (e_in.v if t.from_edge[1] else e_in.u) != t.node or (
            e_out.u if t.to_edge[1] else e_out.v
        ) != t.node:
            raise ValueError(f"{w}: edges {e_in.id} → {e_out.id} do not meet at node {t.node}")
        if t.control not in CONTROLS:
            raise ValueError(f"{w}.control = {t.control!r}: allowed {CONTROLS}")
        if t.maneuver not in MANEUVERS:
            raise ValueError(f"{w}.maneuver = {t.maneuver!r}: allowed {MANEUVERS}")
        _check_path(t.path, w)
    if len(strongly_connected_core(lane_map)) < 2:
        raise ValueError(
            "turns: no two directed edges reach each other through the turns; a route "
            "cannot be planned on this map"
        )


def strongly_connected_core(lane_map: LaneMap) -> list[DirectedEdge]:
    """The largest set of directed edges that all reach each other (sorted), via networkx."""
    import networkx as nx

    g = nx.DiGraph()
    g.add_nodes_from(lane_map.directed_edges())
    g.add_edges_from((t.from_edge, t.to_edge) for t in lane_map.turns)
    if g.number_of_nodes() == 0:
        return []
    core = max(nx.strongly_connected_components(g), key=lambda c: (len(c), min(c)))
    return sorted(core) if len(core) > 1 else []


# --------------------------------------------------------------------------------------------
# Dict form (JSON)


def _path_to_dict(p: LanePath | None) -> dict[str, Any] | None:
    if p is None:
        return None
    return {
        "lanes": p.lanes,
        "width_m": p.width_m,
        "pieces": [[a, b] for a, b in p.pieces],
        "points_xy_m": [[x, y] for x, y in p.points_xy_m],
    }


def lane_map_to_dict(m: LaneMap) -> dict[str, Any]:
    """The JSON-ready form of a lane map (format version 2)."""
    return {
        "format": "sleepcruise-map",
        "version": LANE_MAP_VERSION,
        "name": m.name,
        "source": m.source,
        "nodes": [{"id": n.id, "x_m": n.x_m, "y_m": n.y_m, "control": n.control} for n in m.nodes],
        "edges": [
            {
                "id": e.id,
                "u": e.u,
                "v": e.v,
                "lanes": e.lanes,
                "speed_limit_mps": e.speed_limit_mps,
                "forward": _path_to_dict(fwd),
                "backward": _path_to_dict(bwd),
            }
            for e, (fwd, bwd) in zip(m.edges, m.paths, strict=True)
        ],
        "turns": [
            {
                "id": t.id,
                "node": t.node,
                "from": [t.from_edge[0], DIRECTIONS[0 if t.from_edge[1] else 1]],
                "to": [t.to_edge[0], DIRECTIONS[0 if t.to_edge[1] else 1]],
                "control": t.control,
                "maneuver": t.maneuver,
                "signal_id": t.signal_id,
                "landmark_ids": list(t.landmark_ids),
                "width_m": t.path.width_m,
                "pieces": [[a, b] for a, b in t.path.pieces],
                "points_xy_m": [[x, y] for x, y in t.path.points_xy_m],
            }
            for t in m.turns
        ],
        "landmarks": [{"id": lm.id, "kind": lm.kind, "name": lm.name} for lm in m.landmarks],
        "signal_groups": [{"id": g, "signal_ids": list(s)} for g, s in m.signal_groups],
    }


class _Fields:
    """Typed reads of a JSON object; every failure names the field, its value, what is allowed."""

    def __init__(self, obj: Any, where: str, allowed: tuple[str, ...]) -> None:
        if not isinstance(obj, dict):
            raise ValueError(f"{where} = {_short(obj)}: expected an object with fields {allowed}")
        unknown = sorted(set(obj) - set(allowed))
        if unknown:
            raise ValueError(f"{where}.{unknown[0]}: unknown field (allowed fields: {allowed})")
        self.obj, self.where = obj, where

    def get(self, key: str, default: Any = ...) -> Any:
        if key in self.obj:
            return self.obj[key]
        if default is ...:
            raise ValueError(f"{self.where}.{key} is missing: this field is required")
        return default

    def int(self, key: str, default: Any = ...) -> int:
        v = self.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or abs(v) > L.SEED_MAX:
            raise ValueError(f"{self.where}.{key} = {_short(v)}: expected an integer")
        return v

    def float(self, key: str) -> float:
        return _num(self.get(key), f"{self.where}.{key}")

    def choice(self, key: str, allowed: tuple[str, ...]) -> str:
        v = self.get(key)
        if not isinstance(v, str) or v not in allowed:
            raise ValueError(f"{self.where}.{key} = {_short(v)}: allowed {allowed}")
        return v

    def list(self, key: str, max_len: int, default: Any = ...) -> list[Any]:
        v = self.get(key, default)
        if not isinstance(v, list):
            raise ValueError(f"{self.where}.{key} = {_short(v)}: expected a list")
        if len(v) > max_len:
            raise ValueError(f"{self.where}.{key}: {len(v)} entries, allowed at most {max_len}")
        return v


def _short(value: Any, n: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."


def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{where} = {_short(v)}: expected a finite number")
    return float(v)


def _pairs(raw: list[Any], where: str) -> tuple[tuple[float, float], ...]:
    out = []
    for k, pt in enumerate(raw):
        if not (isinstance(pt, list) and len(pt) == 2):
            raise ValueError(f"{where}[{k}] = {_short(pt)}: expected a pair of numbers")
        out.append((_num(pt[0], f"{where}[{k}][0]"), _num(pt[1], f"{where}[{k}][1]")))
    return tuple(out)


def _path_from(f: _Fields, lanes: int = 1) -> LanePath:
    return LanePath(
        _pairs(f.list("pieces", L.MAX_ROUTE_SEGMENTS), f"{f.where}.pieces"),
        _pairs(f.list("points_xy_m", L.MAX_POLYLINE_POINTS), f"{f.where}.points_xy_m"),
        lanes,
        _num(f.get("width_m", 0.0), f"{f.where}.width_m"),
    )


def _directed(raw: Any, where: str) -> DirectedEdge:
    if not (
        isinstance(raw, list)
        and len(raw) == 2
        and isinstance(raw[0], int)
        and not isinstance(raw[0], bool)
        and raw[1] in DIRECTIONS
    ):
        raise ValueError(f"{where} = {_short(raw)}: expected [edge_id, 'forward'|'backward']")
    return raw[0], raw[1] == "forward"


_MAP_KEYS = (
    "format", "version", "name", "source", "nodes", "edges", "turns", "landmarks", "signal_groups",
)  # fmt: skip
_PATH_KEYS = ("lanes", "width_m", "pieces", "points_xy_m")
_EDGE_KEYS = ("id", "u", "v", "lanes", "speed_limit_mps", "forward", "backward")
_TURN_KEYS = (
    "id", "node", "from", "to", "control", "maneuver", "signal_id", "landmark_ids", "width_m",
    "pieces", "points_xy_m",
)  # fmt: skip


def lane_map_from_dict(data: dict[str, Any]) -> LaneMap:
    """Parse and validate a version-2 map dict; ValueError naming the field on bad content."""
    top = _Fields(data, "map", _MAP_KEYS)
    if top.get("format") != "sleepcruise-map" or top.get("version") != LANE_MAP_VERSION:
        raise ValueError(
            f"format / version = {_short(top.get('format'))} / {_short(top.get('version'))}: "
            f"expected 'sleepcruise-map' / {LANE_MAP_VERSION}"
        )
    name, source = top.get("name"), top.get("source", "")
    if not isinstance(name, str) or not isinstance(source, str):
        raise ValueError(f"name / source = {_short(name)} / {_short(source)}: expected strings")
    nodes = []
    for i, raw in enumerate(top.list("nodes", L.MAX_MAP_NODES)):
        f = _Fields(raw, f"nodes[{i}]", ("id", "x_m", "y_m", "control"))
        nodes.append(
            Node(f.int("id"), f.float("x_m"), f.float("y_m"), f.choice("control", CONTROLS))
        )
    edges, paths = [], []
    for i, raw in enumerate(top.list("edges", L.MAX_MAP_EDGES)):
        f = _Fields(raw, f"edges[{i}]", _EDGE_KEYS)
        edges.append(
            Edge(f.int("id"), f.int("u"), f.int("v"), f.int("lanes"), f.float("speed_limit_mps"))
        )
        pair = []
        for d in DIRECTIONS:
            p = f.get(d, None)
            if p is None:
                pair.append(None)
                continue
            pf = _Fields(p, f"edges[{i}].{d}", _PATH_KEYS)
            pair.append(_path_from(pf, pf.int("lanes", 1)))
        paths.append((pair[0], pair[1]))
    turns = []
    for i, raw in enumerate(top.list("turns", L.MAX_MAP_EDGES * 16, [])):
        f = _Fields(raw, f"turns[{i}]", _TURN_KEYS)
        ids = f.list("landmark_ids", 64, [])
        for k, x in enumerate(ids):
            if isinstance(x, bool) or not isinstance(x, int):
                raise ValueError(f"turns[{i}].landmark_ids[{k}] = {_short(x)}: expected an integer")
        turns.append(
            Turn(
                id=f.int("id"),
                node=f.int("node"),
                from_edge=_directed(f.get("from"), f"turns[{i}].from"),
                to_edge=_directed(f.get("to"), f"turns[{i}].to"),
                control=f.choice("control", CONTROLS),
                maneuver=f.choice("maneuver", MANEUVERS),
                path=_path_from(f),
                signal_id=f.int("signal_id", -1),
                landmark_ids=tuple(ids),
            )
        )
    landmarks = []
    for i, raw in enumerate(top.list("landmarks", L.MAX_MAP_NODES, [])):
        f = _Fields(raw, f"landmarks[{i}]", ("id", "kind", "name"))
        lm_name = f.get("name", "")
        if not isinstance(lm_name, str):
            raise ValueError(f"landmarks[{i}].name = {_short(lm_name)}: expected a string")
        landmarks.append(Landmark(f.int("id"), f.choice("kind", LANDMARK_KINDS), lm_name))
    groups = []
    for i, raw in enumerate(top.list("signal_groups", L.MAX_MAP_NODES, [])):
        f = _Fields(raw, f"signal_groups[{i}]", ("id", "signal_ids"))
        sig = f.list("signal_ids", 256)
        if any(isinstance(x, bool) or not isinstance(x, int) for x in sig):
            raise ValueError(f"signal_groups[{i}].signal_ids = {_short(sig)}: expected integers")
        groups.append((f.int("id"), tuple(sig)))
    lane_map = LaneMap(
        name,
        tuple(nodes),
        tuple(edges),
        paths=tuple(paths),
        turns=tuple(turns),
        landmarks=tuple(landmarks),
        signal_groups=tuple(groups),
        source=source,
    )
    validate_lane_map(lane_map)
    return lane_map
