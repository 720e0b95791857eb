"""The road-map data model: junction nodes, two-way arc edges, and their validation.

A :class:`RoadMap` is an undirected graph: nodes are junctions (with a traffic control) and
edges are two-way roads, each a circular arc between its two nodes. The Town07-like
generator lives in :mod:`envs.maps.town07`, route planning in :mod:`envs.maps.planner`,
reading and writing map files in :mod:`envs.maps.mapfile`; all build on this module.

Geometry conventions: positions in metres, headings in radians counter-clockwise from +x,
curvature in 1/m with positive turning left. An edge's ``bulge_m`` is the signed sagitta of
its arc: positive puts the arc's midpoint to the left of the chord u→v.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from envs import limits as L
from envs.maps.route import CONTROLS, check_speed_limit


@dataclass(frozen=True)
class Node:
    """A junction (or bend) at (x_m, y_m) with its traffic control (one of CONTROLS)."""

    id: int
    x_m: float
    y_m: float
    control: str


@dataclass(frozen=True)
class Edge:
    """A two-way road between nodes u and v.

    lanes: lanes per direction (1 or 2); bulge_m: signed sagitta of the arc (0 = straight,
    positive = midpoint left of the chord u→v).
    """

    id: int
    u: int
    v: int
    lanes: int
    speed_limit_mps: float
    bulge_m: float = 0.0


def wrap_angle_rad(angle_rad: float) -> float:
    """Wrap an angle to (−π, π]."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def arc_length_curvature(chord_m: float, sagitta_m: float) -> tuple[float, float]:
    """Arc length (m) and unsigned curvature (1/m) of the circular arc with this chord/sagitta.

    R = (c²/4 + h²) / (2h), central angle φ = 2·asin(c / (2R)), length = R·φ.
    Needs |h| < c/2 (less than a semicircle).
    """
    h = abs(sagitta_m)
    if h == 0.0:
        return chord_m, 0.0
    if not h < chord_m / 2.0:
        raise ValueError(f"sagitta {sagitta_m} m must satisfy |h| < chord/2 = {chord_m / 2} m")
    radius_m = (chord_m * chord_m / 4.0 + h * h) / (2.0 * h)
    angle_rad = 2.0 * math.asin(min(1.0, chord_m / (2.0 * radius_m)))
    return radius_m * angle_rad, 1.0 / radius_m


def arc_points_xy(
    x0_m: float, y0_m: float, heading0_rad: float, curvature_1pm: float, s_m: np.ndarray
) -> np.ndarray:
    """Points (n, 2) at arc lengths ``s_m`` along a constant-curvature path (exact)."""
    s = np.asarray(s_m, dtype=float)
    if abs(curvature_1pm) < 1e-12:
        x = x0_m + s * math.cos(heading0_rad)
        y = y0_m + s * math.sin(heading0_rad)
    else:
        psi = heading0_rad + curvature_1pm * s
        x = x0_m + (np.sin(psi) - math.sin(heading0_rad)) / curvature_1pm
        y = y0_m - (np.cos(psi) - math.cos(heading0_rad)) / curvature_1pm
    return np.column_stack([x, y])


@dataclass(frozen=True)
class RoadMap:
    """A road network: junction nodes and two-way arc edges (immutable)."""

    name: str
    nodes: tuple[Node, ...]
    edges: tuple[Edge, ...]

    @cached_property
    def _node_by_id(self) -> dict[int, Node]:
        return {n.id: n for n in self.nodes}

    @cached_property
    def _incident(self) -> dict[int, tuple[Edge, ...]]:
        inc: dict[int, list[Edge]] = {n.id: [] for n in self.nodes}
        for e in self.edges:
            inc.setdefault(e.u, []).append(e)
            if e.v != e.u:
                inc.setdefault(e.v, []).append(e)
        return {k: tuple(v) for k, v in inc.items()}

    def node(self, node_id: int) -> Node:
        """The node with this id (KeyError if absent)."""
        return self._node_by_id[node_id]

    def incident_edges(self, node_id: int) -> tuple[Edge, ...]:
        """Edges touching this node."""
        return self._incident.get(node_id, ())

    def degree(self, node_id: int) -> int:
        return len(self.incident_edges(node_id))

    def edge_chord_m(self, edge: Edge) -> float:
        """Straight-line distance between the edge's nodes (m)."""
        a, b = self.node(edge.u), self.node(edge.v)
        return math.hypot(b.x_m - a.x_m, b.y_m - a.y_m)

    def edge_length_m(self, edge: Edge) -> float:
        """Arc length of the edge (m)."""
        return arc_length_curvature(self.edge_chord_m(edge), edge.bulge_m)[0]

    def edge_curvature_1pm(self, edge: Edge, reverse: bool = False) -> float:
        """Signed curvature (1/m) travelling u→v (or v→u with ``reverse``), positive = left."""
        k = arc_length_curvature(self.edge_chord_m(edge), edge.bulge_m)[1]
        if k == 0.0:
            return 0.0
        signed = -math.copysign(k, edge.bulge_m)
        return -signed if reverse else signed

    def edge_headings_rad(self, edge: Edge, reverse: bool = False) -> tuple[float, float]:
        """Tangent headings (rad) at the start and at the end of the edge, in travel direction."""
        a, b = self.node(edge.u), self.node(edge.v)
        if reverse:
            a, b = b, a
        chord_heading = math.atan2(b.y_m - a.y_m, b.x_m - a.x_m)
        half_turn = 0.5 * self.edge_curvature_1pm(edge, reverse) * self.edge_length_m(edge)
        return (
            wrap_angle_rad(chord_heading - half_turn),
            wrap_angle_rad(chord_heading + half_turn),
        )

    def edge_polyline(
        self, edge: Edge, step_m: float, reverse: bool = False, upto_m: float | None = None
    ) -> np.ndarray:
        """Points (n, 2) along the edge about every ``step_m`` metres, both ends included.

        ``upto_m`` stops the polyline that far along the edge (for a route cut mid-edge).
        """
        if step_m <= 0:
            raise ValueError(f"step_m = {step_m}: must be > 0")
        length_m = self.edge_length_m(edge)
        end_m = length_m if upto_m is None else min(max(upto_m, 0.0), length_m)
        n = max(2, math.ceil(end_m / step_m) + 1)
        start = self.node(edge.v if reverse else edge.u)
        psi0 = self.edge_headings_rad(edge, reverse)[0]
        kappa = self.edge_curvature_1pm(edge, reverse)
        return arc_points_xy(start.x_m, start.y_m, psi0, kappa, np.linspace(0.0, end_m, n))

    def is_connected(self) -> bool:
        """Whether every node can be reached from every other."""
        if not self.nodes:
            return False
        seen = {self.nodes[0].id}
        todo = deque(seen)
        while todo:
            nid = todo.popleft()
            for e in self.incident_edges(nid):
                other = e.v if e.u == nid else e.u
                if other not in seen:
                    seen.add(other)
                    todo.append(other)
        return len(seen) == len(self.nodes)


def validate_nodes(nodes: Sequence[Node]) -> set[int]:
    """Node ids unique, coordinates finite and within ``limits.MAP_COORD_MAX_M``, controls
    known; ValueError naming ``nodes[i].field``, the value and what is allowed (every map
    format's nodes: :class:`RoadMap` and :class:`envs.maps.lanemap.LaneMap`). The node ids."""
    ids: set[int] = set()
    for i, n in enumerate(nodes):
        if n.id in ids:
            raise ValueError(f"nodes[{i}].id = {n.id}: duplicate node id")
        ids.add(n.id)
        for name in ("x_m", "y_m"):
            x = getattr(n, name)
            if not (math.isfinite(x) and abs(x) <= L.MAP_COORD_MAX_M):
                raise ValueError(
                    f"nodes[{i}].{name} = {x}: allowed a finite number in "
                    f"[-{L.MAP_COORD_MAX_M:g}, {L.MAP_COORD_MAX_M:g}] m"
                )
        if n.control not in CONTROLS:
            raise ValueError(f"nodes[{i}].control = {n.control!r}: allowed {CONTROLS}")
    return ids


def validate_road_map(road_map: RoadMap) -> None:
    """Raise ValueError (naming the field, value and what is allowed) if the map is unusable.

    Routes are random walks without U-turns, so every node needs at least two edges and the
    graph must be connected. Bounds (:mod:`envs.limits`): at most 100 000 nodes and 200 000
    edges; |x_m|, |y_m| ≤ 1000 km; chords 1 m … 100 km; speed limits in [1, 70] m/s; arc
    curvature ≤ 1/3 m⁻¹ (turn radius ≥ 3 m).
    """
    if len(road_map.nodes) < 2:
        raise ValueError(f"nodes: {len(road_map.nodes)} node(s), a map needs at least 2")
    if len(road_map.nodes) > L.MAX_MAP_NODES:
        raise ValueError(f"nodes: {len(road_map.nodes)} nodes, allowed at most {L.MAX_MAP_NODES}")
    if not road_map.edges:
        raise ValueError("edges: empty, a map needs at least one edge")
    if len(road_map.edges) > L.MAX_MAP_EDGES:
        raise ValueError(f"edges: {len(road_map.edges)} edges, allowed at most {L.MAX_MAP_EDGES}")
    ids = validate_nodes(road_map.nodes)
    edge_ids: set[int] = set()
    for i, e in enumerate(road_map.edges):
        if e.id in edge_ids:
            raise ValueError(f"edges[{i}].id = {e.id}: duplicate edge id")
        edge_ids.add(e.id)
        for end in ("u", "v"):
            if getattr(e, end) not in ids:
                raise ValueError(
                    f"edges[{i}].{end} = {getattr(e, end)}: no node with this id "
                    f"(node ids {min(ids)}..{max(ids)})"
                )
        if e.u == e.v:
            raise ValueError(f"edges[{i}].v = {e.v}: equals u, an edge needs two distinct nodes")
        if e.lanes not in (1, 2):
            raise ValueError(f"edges[{i}].lanes = {e.lanes}: allowed 1 or 2")
        check_speed_limit(e.speed_limit_mps, f"edges[{i}].speed_limit_mps")
        chord_m = road_map.edge_chord_m(e)
        if chord_m < L.EDGE_CHORD_MIN_M:
            raise ValueError(
                f"edges[{i}] chord = {chord_m:.3f} m: nodes {e.u} and {e.v} must be ≥ 1 m apart"
            )
        if chord_m > L.EDGE_CHORD_MAX_M:
            raise ValueError(
                f"edges[{i}] chord = {chord_m:.3f} m: nodes {e.u} and {e.v} may be at most "
                f"{L.EDGE_CHORD_MAX_M:g} m apart"
            )
        if not (math.isfinite(e.bulge_m) and abs(e.bulge_m) < chord_m / 2.0):
            raise ValueError(
                f"edges[{i}].bulge_m = {e.bulge_m}: allowed |bulge_m| < chord/2 = "
                f"{chord_m / 2.0:.3f} m"
            )
        curvature_1pm = arc_length_curvature(chord_m, e.bulge_m)[1]
        if curvature_1pm > L.CURVATURE_MAX_1PM:
            raise ValueError(
                f"edges[{i}].bulge_m = {e.bulge_m}: the arc's radius {1.0 / curvature_1pm:.3f} m "
                f"is below the {L.MIN_TURN_RADIUS_M:g} m minimum turn radius (curvature "
                f"{curvature_1pm:.4g} > {L.CURVATURE_MAX_1PM:.4g} 1/m); use a smaller |bulge_m|"
            )
    for i, n in enumerate(road_map.nodes):
        if road_map.degree(n.id) < 2:
            raise ValueError(
                f"nodes[{i}] (id {n.id}) degree = {road_map.degree(n.id)}: every node needs "
                "at least 2 edges (routes must not dead-end)"
            )
    if not road_map.is_connected():
        raise ValueError("edges: the road graph is not connected (every node must be reachable)")


# ---------------------------------------------------------------------------------------------
# Town07-like generator
