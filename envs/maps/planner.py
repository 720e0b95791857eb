"""Route planning (docs/model.md#route-and-map): a trip's map and route.

:func:`plan_route` turns a random walk over a :class:`envs.maps.roadmap.RoadMap` into a
:class:`envs.maps.route.Route`; :func:`plan_nav_route` plans one on a
:class:`envs.maps.lanemap.LaneMap` the way a navigation app would. :func:`build_route` gives
a trip its map — built by the ``map.kind``'s builder (:mod:`envs.map_kinds`) or read from a
map file — and its route.

Geometry conventions: positions in metres, headings in radians counter-clockwise from +x,
curvature in 1/m with positive turning left (:mod:`envs.maps.roadmap`).
"""

from __future__ import annotations

import functools
import importlib
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from envs.config import ConfigError
from envs.map_kinds import map_kind
from envs.maps.lanemap import LaneMap, LanePath, Turn, strongly_connected_core
from envs.maps.mapfile import load_map, load_route
from envs.maps.roadmap import RoadMap, wrap_angle_rad
from envs.maps.route import Junction, Route, Segment
from envs.seeding import setting_word

if TYPE_CHECKING:
    from envs.config import EnvConfig


#: Junction turn radii (m): right turns are tighter than left turns (they cut the near corner).
RIGHT_TURN_RADIUS_M = 9.0
LEFT_TURN_RADIUS_M = 14.0
#: Heading changes below this count as "straight" through the junction (rad).
STRAIGHT_MAX_TURN_RAD = math.radians(30.0)
#: A straight crossing is a gentle arc of at least this length (m) and at least this radius (m).
STRAIGHT_THROUGH_LENGTH_M = 10.0
STRAIGHT_THROUGH_MIN_RADIUS_M = 40.0
#: Shortest segment a route may contain (m); shorter pieces are merged into their neighbour.
MIN_SEGMENT_M = 0.5
#: Spacing of the route's plotting polyline (m).
POLYLINE_STEP_M = 2.0
#: Second seed word that gives route planning its own random stream.
ROUTE_STREAM_KEY = 0x2047E


# ---------------------------------------------------------------------------------------------
# Route planning


def turn_arc(delta_psi_rad: float) -> tuple[float, float, str]:
    """Length (m), signed curvature (1/m) and manoeuvre of a junction turn changing heading by
    ``delta_psi_rad`` (positive = left); curvature × length equals the heading change exactly.
    """
    mag = abs(delta_psi_rad)
    if mag < STRAIGHT_MAX_TURN_RAD:
        length_m = max(STRAIGHT_THROUGH_LENGTH_M, STRAIGHT_THROUGH_MIN_RADIUS_M * mag)
        maneuver = "straight"
    elif delta_psi_rad > 0:
        length_m = LEFT_TURN_RADIUS_M * mag
        maneuver = "left"
    else:
        length_m = RIGHT_TURN_RADIUS_M * mag
        maneuver = "right"
    return length_m, delta_psi_rad / length_m, maneuver


def checkpoint_positions_m(length_m: float, spacing_m: float) -> np.ndarray:
    """Checkpoints every ``spacing_m`` from 0, the last at ``length_m``; a remainder shorter
    than half a spacing is merged into the previous section."""
    if length_m <= 0 or spacing_m <= 0:
        raise ValueError(f"length_m = {length_m}, spacing_m = {spacing_m}: both must be > 0")
    n_full = int(math.floor(length_m / spacing_m + 1e-9))
    cps = [k * spacing_m for k in range(n_full + 1)]
    remainder_m = length_m - cps[-1]
    if remainder_m <= 1e-6 * spacing_m or (remainder_m < 0.5 * spacing_m and len(cps) > 1):
        cps[-1] = length_m
    else:
        cps.append(length_m)
    if len(cps) < 2:
        cps = [0.0, length_m]
    return np.array(cps, dtype=float)


@dataclass(frozen=True)
class _Piece:
    length_m: float
    curvature_1pm: float
    speed_limit_mps: float
    lanes: int
    edge_id: int
    is_junction_turn: bool
    junction: tuple[str, str, int] | None = None  # (control, maneuver, node_id)
    edge_reverse: bool = False


def plan_route(
    road_map: RoadMap,
    rng: np.random.Generator,
    length_m: float,
    checkpoint_spacing_m: float,
) -> Route:
    """A route of exactly ``length_m`` metres: a random walk over ``road_map``.

    No immediate U-turns; edges used among the last 8 are 20× less likely to be chosen. Each
    traversed edge is one segment; each node passed becomes a junction turn segment (see
    :func:`turn_arc`) whose start is the junction's stop line. The walk is cut exactly at
    ``length_m``; a last piece shorter than MIN_SEGMENT_M is merged into its predecessor.
    """
    if not length_m > 0:
        raise ValueError(f"length_m = {length_m}: must be > 0")
    start = road_map.nodes[int(rng.integers(len(road_map.nodes)))]
    node_id = start.id
    first_choices = road_map.incident_edges(node_id)
    if not first_choices:
        raise ValueError(f"node {node_id} has no edges: validate_road_map() the map first")
    edge = first_choices[int(rng.integers(len(first_choices)))]
    recent: deque[int] = deque(maxlen=8)
    pieces: list[_Piece] = []
    total_m = 0.0
    while True:
        reverse = edge.u != node_id
        edge_len = road_map.edge_length_m(edge)
        pieces.append(
            _Piece(
                edge_len,
                road_map.edge_curvature_1pm(edge, reverse),
                edge.speed_limit_mps,
                edge.lanes,
                edge.id,
                False,
                edge_reverse=reverse,
            )
        )
        total_m += edge_len
        recent.append(edge.id)
        node_id = edge.u if reverse else edge.v
        if total_m >= length_m:
            break
        # Next edge: no U-turn, prefer edges not used recently.
        options = [e for e in road_map.incident_edges(node_id) if e.id != edge.id]
        if not options:
            raise ValueError(
                f"node {node_id} has degree {road_map.degree(node_id)}: routes need degree ≥ 2"
            )
        weights = np.array([0.05 if e.id in recent else 1.0 for e in options])
        nxt = options[int(rng.choice(len(options), p=weights / weights.sum()))]
        psi_in = road_map.edge_headings_rad(edge, reverse)[1]
        psi_out = road_map.edge_headings_rad(nxt, nxt.u != node_id)[0]
        turn_len, turn_kappa, maneuver = turn_arc(wrap_angle_rad(psi_out - psi_in))
        node = road_map.node(node_id)
        pieces.append(
            _Piece(
                turn_len,
                turn_kappa,
                edge.speed_limit_mps,
                1,
                -1,
                True,
                junction=(node.control, maneuver, node_id),
            )
        )
        total_m += turn_len
        edge = nxt
        if total_m >= length_m:
            break

    # Cut exactly at length_m.
    segments: list[Segment] = []
    junctions: list[Junction] = []
    s_m = 0.0
    last_edge_upto: float | None = None
    used_pieces = 0
    for p in pieces:
        remaining_m = length_m - s_m
        seg_len = min(p.length_m, remaining_m)
        if remaining_m - seg_len < MIN_SEGMENT_M:
            seg_len = remaining_m  # absorb a sub-minimum tail into this piece
        segments.append(
            Segment(
                s_m,
                seg_len,
                p.curvature_1pm,
                p.speed_limit_mps,
                p.lanes,
                p.edge_id,
                p.is_junction_turn,
            )
        )
        if p.junction is not None:
            control, maneuver, nid = p.junction
            junctions.append(Junction(s_m, control, maneuver, nid))
        if not p.is_junction_turn:
            last_edge_upto = seg_len
        used_pieces += 1
        s_m += seg_len
        if s_m >= length_m - 1e-9:
            break
    # Make the end exact (floating sums).
    last = segments[-1]
    segments[-1] = Segment(
        last.s_start_m,
        length_m - last.s_start_m,
        last.curvature_1pm,
        last.speed_limit_mps,
        last.lanes,
        last.edge_id,
        last.is_junction_turn,
    )

    polyline = _route_polyline(road_map, pieces[:used_pieces], start.id, last_edge_upto)
    route = Route(
        segments=tuple(segments),
        junctions=tuple(junctions),
        checkpoints_m=checkpoint_positions_m(length_m, checkpoint_spacing_m),
        polyline_xy_m=polyline,
        map_name=road_map.name,
    )
    route.validate()
    return route


def _route_polyline(
    road_map: RoadMap, pieces: list[_Piece], start_node: int, last_edge_upto_m: float | None
) -> np.ndarray:
    """The route's 2-D path about every POLYLINE_STEP_M metres (edges only; corners approximate)."""
    edge_pieces = [p for p in pieces if not p.is_junction_turn]
    by_id = {e.id: e for e in road_map.edges}
    chunks: list[np.ndarray] = []
    for i, p in enumerate(edge_pieces):
        upto = last_edge_upto_m if i == len(edge_pieces) - 1 else None
        pts = road_map.edge_polyline(by_id[p.edge_id], POLYLINE_STEP_M, p.edge_reverse, upto)
        chunks.append(pts if i == 0 else pts[1:])
    if not chunks:
        n = road_map.node(start_node)
        return np.array([[n.x_m, n.y_m]])
    return np.vstack(chunks)


# ---------------------------------------------------------------------------------------------
# Navigation routes on lane maps (CARLA Town07, converted OpenDRIVE maps)

#: Draws of a new destination before a route gives up (each differs from the current edge
#: with probability ≥ 1/2, so this is never reached on a valid map).
MAX_DESTINATION_DRAWS = 64


def _nav_graph(lane_map: LaneMap, objective: str):  # noqa: ANN202 (networkx.DiGraph)
    """The directed-edge graph of a lane map (its strongly connected core), arcs via turns,
    weighted by the time (``"fastest"``, s at the posted limits) or length (``"shortest"``, m)
    of the turn and the edge it leads to."""
    import networkx as nx

    core = strongly_connected_core(lane_map)
    in_core = set(core)
    g = nx.DiGraph()
    g.add_nodes_from(core)
    for t in lane_map.turns:
        pair = (t.from_edge, t.to_edge)
        if t.from_edge in in_core and t.to_edge in in_core and not g.has_edge(*pair):
            e_in, e_out = lane_map.edge_by_id(t.from_edge[0]), lane_map.edge_by_id(t.to_edge[0])
            len_out = lane_map.lane_path(t.to_edge).length_m  # type: ignore[union-attr]
            if objective == "fastest":
                w = t.path.length_m / e_in.speed_limit_mps + len_out / e_out.speed_limit_mps
            else:
                w = t.path.length_m + len_out
            g.add_edge(t.from_edge, t.to_edge, weight=w, turn=t)
    return g, core


def plan_nav_route(
    lane_map: LaneMap,
    rng: np.random.Generator,
    length_m: float,
    checkpoint_spacing_m: float,
    objective: str = "fastest",
) -> Route:
    """A route of exactly ``length_m`` metres planned the way a navigation app would.

    Origin and destinations are directed edges drawn uniformly (``rng``) from the map's
    strongly connected core; each leg is the fastest (or shortest) path to the destination
    (networkx Dijkstra over the allowed turns); legs are chained, a new destination drawn on
    arrival, until the length is reached, then the route is cut exactly at ``length_m``. Each
    edge piece and each turn piece is one segment (the map's measured curvature); a turn
    through a junction starts at its stop line with the approach's own control.
    """
    import networkx as nx

    if not length_m > 0:
        raise ValueError(f"length_m = {length_m}: must be > 0")
    if objective not in ("fastest", "shortest"):
        raise ValueError(f"objective = {objective!r}: allowed 'fastest' or 'shortest'")
    g, core = _nav_graph(lane_map, objective)
    current = core[int(rng.integers(len(core)))]
    legs: list[tuple[Turn | None, tuple[int, bool]]] = [(None, current)]
    total_m = lane_map.lane_path(current).length_m  # type: ignore[union-attr]
    while total_m < length_m:
        for _ in range(MAX_DESTINATION_DRAWS):
            dest = core[int(rng.integers(len(core)))]
            if dest != current:
                break
        else:
            raise ValueError(f"map {lane_map.name!r}: no destination other than {current}")
        path = nx.dijkstra_path(g, current, dest, weight="weight")
        for a, b in zip(path, path[1:], strict=False):
            turn = g.edges[a, b]["turn"]
            legs.append((turn, b))
            total_m += turn.path.length_m + lane_map.lane_path(b).length_m  # type: ignore[union-attr]
            if total_m >= length_m:
                break
        current = path[-1] if total_m < length_m else legs[-1][1]
    return _route_from_legs(lane_map, legs, length_m, checkpoint_spacing_m)


def _route_from_legs(
    lane_map: LaneMap,
    legs: list[tuple[Turn | None, tuple[int, bool]]],
    length_m: float,
    checkpoint_spacing_m: float,
) -> Route:
    """Segments, junctions and polyline of a chain of (turn into, directed edge), cut exactly
    at ``length_m`` (a tail shorter than MIN_SEGMENT_M is absorbed by the piece before it)."""
    segments: list[Segment] = []
    junctions: list[Junction] = []
    points: list[np.ndarray] = []
    s_m = 0.0
    done = False
    for turn, directed in legs:
        edge = lane_map.edge_by_id(directed[0])
        epath = lane_map.lane_path(directed)
        parts: list[tuple[LanePath, int, int, bool]] = []
        if turn is not None and turn.path.pieces:
            parts.append((turn.path, -1, 1, True))
        parts.append((epath, edge.id, epath.lanes, False))  # type: ignore[arg-type]
        limit_in = edge.speed_limit_mps if turn is None else lane_map.edge_by_id(
            turn.from_edge[0]
        ).speed_limit_mps
        for path, edge_id, lanes, is_turn in parts:
            if is_turn:
                junctions.append(Junction(s_m, turn.control, turn.maneuver, turn.node))  # type: ignore[union-attr]
            limit = limit_in if is_turn else edge.speed_limit_mps
            start_m = s_m
            for piece_m, kappa in path.pieces:
                remaining_m = length_m - s_m
                seg_m = min(piece_m, remaining_m)
                if remaining_m - seg_m < MIN_SEGMENT_M:
                    seg_m = remaining_m
                segments.append(Segment(s_m, seg_m, kappa, limit, lanes, edge_id, is_turn))
                s_m += seg_m
                if s_m >= length_m - 1e-9:
                    done = True
                    break
            points.append(_cut_points(path.points_xy_m, s_m - start_m, first=not points))
            if done:
                break
        if done:
            break
    last = segments[-1]
    segments[-1] = Segment(
        last.s_start_m, length_m - last.s_start_m, last.curvature_1pm, last.speed_limit_mps,
        last.lanes, last.edge_id, last.is_junction_turn,
    )  # fmt: skip
    route = Route(
        segments=tuple(segments),
        junctions=tuple(junctions),
        checkpoints_m=checkpoint_positions_m(length_m, checkpoint_spacing_m),
        polyline_xy_m=np.vstack(points),
        map_name=lane_map.name,
    )
    route.validate()
    return route


def _cut_points(points_xy_m: tuple, upto_m: float, first: bool) -> np.ndarray:
    """A path's points up to ``upto_m`` along it (the first point dropped unless ``first``:
    it repeats the previous path's last)."""
    pts = np.asarray(points_xy_m, dtype=float).reshape(-1, 2)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    pts = pts[: max(1, int(np.searchsorted(s, upto_m + 1e-6, side="right")))]
    return pts if first else pts[1:]


@functools.lru_cache(maxsize=8)
def _load_map_cached(path: str, mtime_ns: int, size: int) -> RoadMap:
    """A map file's content, re-read when the file changes (keyed by mtime and size)."""

    return load_map(path)


def clear_map_cache() -> None:
    """Forget the map files read in this process (they are cached by path, mtime and size)."""
    _load_map_cached.cache_clear()


@functools.cache
def _map_builder(entry_point: str) -> Callable[..., RoadMap]:
    """The function a map kind's builder entry point (``"module:function"``,
    :attr:`envs.map_kinds.MapKind.builder`) names, its module imported on first use (cached:
    once per process)."""
    module_name, sep, function_name = entry_point.partition(":")
    if not sep or not module_name or not function_name:
        raise ValueError(f"map builder {entry_point!r}: expected 'module:function'")
    builder = getattr(importlib.import_module(module_name), function_name, None)
    if not callable(builder):
        raise ValueError(f"map builder {entry_point!r}: {module_name} has no function "
                         f"{function_name!r}")
    return builder


def _trip_map(config: EnvConfig) -> RoadMap:
    """The map of ``config.map``: read from ``map.path`` for ``kind == "file"`` (cached by
    path, mtime and size: a changed file is re-read), else built by the kind's builder
    (:mod:`envs.map_kinds`), of ``map.map_seed`` when the kind is seeded (builders cache
    their maps)."""
    kind = map_kind(config.map.kind)
    if kind.builder is None:  # "file": the map file at map.path
        path = Path(str(config.map.path)).resolve()
        stat = path.stat() if path.is_file() else None
        return _load_map_cached(
            str(path), stat.st_mtime_ns if stat else -1, stat.st_size if stat else -1
        )
    build = _map_builder(kind.builder)
    return build(int(config.map.map_seed)) if kind.seeded else build()


def _route_file(config: EnvConfig, road_map: RoadMap) -> Route:
    """The route of ``config.route.path``, refused (ConfigError naming both maps) when it was
    planned on another map than the trip's: its ``map_name`` (which every route the planner
    plans, and so every saved route file, records) is not the trip map's name. A route file
    without a ``map_name`` (written by hand) names no map and is taken as it is."""
    route = load_route(config.route.path)
    if route.map_name and route.map_name != road_map.name:
        where = (f"map.path = {config.map.path!r}" if config.map.kind == "file"
                 else f"map.map_seed = {config.map.map_seed}" if map_kind(config.map.kind).seeded
                 else "")
        raise ConfigError(
            f"route.path = {str(config.route.path)!r}: the route was planned on map "
            f"{route.map_name!r}, but this trip's map is {road_map.name!r} (map.kind = "
            f"{config.map.kind!r}{', ' + where if where else ''}); drive it on the map it was "
            "planned on, or plan a route on this map")
    return route


def build_route(config: EnvConfig, trip_seed: int) -> tuple[RoadMap, Route]:
    """The map and route a trip runs on.

    Map: :func:`_trip_map` (built by the ``map.kind``'s builder, or read from ``map.path``).
    Route: loaded from ``config.route.path`` if given (the file wins over length and
    spacing; a route planned on another map is refused, :func:`_route_file`), else planned
    from ``config.route.route_seed`` (a fixed route, the same in every setting) or, when that
    is None, from (``config.traffic.setting_index``, ``trip_seed``) on its own random stream:
    the same seed in two settings gives two routes. Without a setting the stream is the one
    used before settings were mixed in (``[trip_seed, ROUTE_STREAM_KEY]``). Planned on a
    :class:`envs.maps.lanemap.LaneMap` by :func:`plan_nav_route`, on a
    :class:`envs.maps.roadmap.RoadMap` by :func:`plan_route`.
    """
    road_map = _trip_map(config)
    if config.route.path:
        return road_map, _route_file(config, road_map)
    if config.route.route_seed is not None:
        words = [int(config.route.route_seed), ROUTE_STREAM_KEY]
    else:
        words = [int(trip_seed), ROUTE_STREAM_KEY]
        if config.traffic.setting_index is not None:
            words.append(setting_word(config.traffic.setting_index))
    rng = np.random.default_rng(np.random.SeedSequence(words))
    planner = plan_nav_route if isinstance(road_map, LaneMap) else plan_route
    route = planner(road_map, rng, config.route.length_m, config.route.checkpoint_spacing_m)
    return road_map, route
