"""Map and route files: human-readable JSON, validated on load, written atomically.

A map file describes a user's own road network (docs/model.md#map-and-route-files: "a map can
also be loaded from a file")::

    {"format": "sleepcruise-map", "version": 1, "name": "my-town",
     "nodes": [{"id": 0, "x_m": 0.0, "y_m": 0.0, "control": "stop"}, ...],
     "edges": [{"id": 0, "u": 0, "v": 1, "lanes": 1, "speed_limit_mps": 11.176,
                "bulge_m": 0.0}, ...]}

An edge may give ``speed_limit_mph`` instead of ``speed_limit_mps``; ``bulge_m`` defaults to 0.
A version-2 map (``"version": 2``) carries measured lane geometry, junction movements and
per-approach controls instead of arcs (:mod:`envs.maps.lanemap`; written by ``sleepcruise maps
import`` from OpenDRIVE, :mod:`envs.maps.opendrive`); it loads as a
:class:`envs.maps.lanemap.LaneMap`.
A route file holds a planned :class:`envs.maps.route.Route` exactly (floats round-trip bit for bit).
Bad content is refused with a :class:`envs.config.ConfigError` (a ValueError) naming the file,
the field (``edges[3].lanes``), its value and what is allowed. Files get the bounds of
:mod:`envs.limits` (the config's): posted speed limits in [1, 70] m/s, curvature ≤ 1/3 m⁻¹, a
route at most 100 km long with at most 2000 sections, bounded counts of nodes, edges, segments
and points.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from envs import limits as L
from envs.config import ConfigError, read_text_file
from envs.io import atomic_write_text
from envs.maps.lanemap import LANE_MAP_VERSION, LaneMap, lane_map_from_dict, lane_map_to_dict
from envs.maps.roadmap import Edge, Node, RoadMap, validate_road_map
from envs.maps.route import CONTROLS, MANEUVERS, Junction, Route, Segment, check_speed_limit
from envs.units import MPH_TO_MPS

MAP_FORMAT = "sleepcruise-map"
ROUTE_FORMAT = "sleepcruise-route"
FORMAT_VERSION = 1

_MISSING = object()


# --------------------------------------------------------------------------------------------
# Field parsing: every failure names the field, its value and what is allowed.


def _get(obj: dict[str, Any], key: str, where: str, default: Any = _MISSING) -> Any:
    if key in obj:
        return obj[key]
    if default is _MISSING:
        raise ValueError(f"{where}.{key} is missing: this field is required")
    return default


def _check_keys(obj: Any, where: str, allowed: tuple[str, ...]) -> dict[str, Any]:
    if not isinstance(obj, dict):
        raise ValueError(f"{where} = {_short(obj)}: expected an object with fields {allowed}")
    unknown = sorted(set(obj) - set(allowed))
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown field (allowed fields: {allowed})")
    return obj


def _int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{where} = {_short(value)}: expected an integer")
    if abs(value) > L.SEED_MAX:
        raise ValueError(
            f"{where} = {_short(value)}: allowed an integer of magnitude <= {L.SEED_MAX}"
        )
    return value


def _float(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{where} = {_short(value)}: expected a finite number")
    return float(value)


def _bounded(value: Any, where: str, top: float, unit: str) -> float:
    """A finite number in (0, top]."""
    x = _float(value, where)
    if not 0.0 < x <= top:
        raise ValueError(f"{where} = {value!r}: allowed (0, {top:.6g}] {unit}")
    return x


def _choice(value: Any, where: str, allowed: tuple[str, ...]) -> str:
    if value not in allowed or not isinstance(value, str):
        raise ValueError(f"{where} = {_short(value)}: allowed {allowed}")
    return value


def _list(value: Any, where: str, max_len: int | None = None) -> list[Any]:
    if not isinstance(value, list):
        raise ValueError(f"{where} = {_short(value)}: expected a list")
    if max_len is not None and len(value) > max_len:
        raise ValueError(f"{where}: {len(value)} entries, allowed at most {max_len}")
    return value


def _short(value: Any, n: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."


def _read_json(path: str | Path, kind: str) -> dict[str, Any]:
    p = Path(path)
    text = read_text_file(p, kind)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f"{kind} file {str(p)!r} is not valid JSON: {err}") from None
    except RecursionError:
        raise ConfigError(f"{kind} file {str(p)!r}: JSON nested too deeply") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{kind} file {str(p)!r}: expected a JSON object at the top level")
    return data


def _check_header(data: dict[str, Any], fmt: str, where: str) -> None:
    got = _get(data, "format", where)
    if got != fmt:
        raise ValueError(f"format = {got!r}: expected {fmt!r}")
    version = _get(data, "version", where)
    if version != FORMAT_VERSION:
        raise ValueError(f"version = {version!r}: supported version {FORMAT_VERSION}")


def _dump_records(key: str, records: list[Any], last: bool = False) -> list[str]:
    """A JSON list written one record per line (readable, diffable)."""
    if not records:
        return [f'  "{key}": []' + ("" if last else ",")]
    lines = [f'  "{key}": [']
    for i, rec in enumerate(records):
        lines.append("    " + json.dumps(rec) + ("," if i < len(records) - 1 else ""))
    lines.append("  ]" + ("" if last else ","))
    return lines


# --------------------------------------------------------------------------------------------
# Maps

_NODE_FIELDS = ("id", "x_m", "y_m", "control")
_EDGE_FIELDS = ("id", "u", "v", "lanes", "speed_limit_mps", "speed_limit_mph", "bulge_m")


def map_to_dict(road_map: RoadMap) -> dict[str, Any]:
    """The JSON-ready form of a map."""
    return {
        "format": MAP_FORMAT,
        "version": FORMAT_VERSION,
        "name": road_map.name,
        "nodes": [
            {"id": n.id, "x_m": n.x_m, "y_m": n.y_m, "control": n.control} for n in road_map.nodes
        ],
        "edges": [
            {
                "id": e.id,
                "u": e.u,
                "v": e.v,
                "lanes": e.lanes,
                "speed_limit_mps": e.speed_limit_mps,
                "bulge_m": e.bulge_m,
            }
            for e in road_map.edges
        ],
    }


def map_from_dict(data: dict[str, Any]) -> RoadMap:
    """Parse and validate a map dict (see the module docstring); ValueError on bad content.
    A version-2 map (lane geometry, turns: :mod:`envs.maps.lanemap`) gives a LaneMap."""
    if isinstance(data, dict) and data.get("version") == LANE_MAP_VERSION:
        return lane_map_from_dict(data)
    _check_keys(data, "map", ("format", "version", "name", "nodes", "edges"))
    _check_header(data, MAP_FORMAT, "map")
    name = _get(data, "name", "map")
    if not isinstance(name, str):
        raise ValueError(f"name = {name!r}: expected a string")
    nodes = []
    for i, raw in enumerate(_list(_get(data, "nodes", "map"), "nodes", L.MAX_MAP_NODES)):
        w = f"nodes[{i}]"
        _check_keys(raw, w, _NODE_FIELDS)
        nodes.append(
            Node(
                id=_int(_get(raw, "id", w), f"{w}.id"),
                x_m=_float(_get(raw, "x_m", w), f"{w}.x_m"),
                y_m=_float(_get(raw, "y_m", w), f"{w}.y_m"),
                control=_choice(_get(raw, "control", w), f"{w}.control", CONTROLS),
            )
        )
    edges = []
    for i, raw in enumerate(_list(_get(data, "edges", "map"), "edges", L.MAX_MAP_EDGES)):
        w = f"edges[{i}]"
        _check_keys(raw, w, _EDGE_FIELDS)
        lanes = _int(_get(raw, "lanes", w), f"{w}.lanes")
        if lanes not in (1, 2):
            raise ValueError(f"{w}.lanes = {lanes!r}: allowed 1 or 2 (lanes per direction)")
        has_mps, has_mph = "speed_limit_mps" in raw, "speed_limit_mph" in raw
        if has_mps == has_mph:
            raise ValueError(
                f"{w}.speed_limit_mps is {'ambiguous' if has_mps else 'missing'}: "
                "give exactly one of speed_limit_mps or speed_limit_mph"
            )
        if has_mps:
            where = f"{w}.speed_limit_mps"
            limit_mps = check_speed_limit(_float(raw["speed_limit_mps"], where), where)
        else:
            where = f"{w}.speed_limit_mph"
            limit_mps = check_speed_limit(
                _float(raw["speed_limit_mph"], where), where, "mph", MPH_TO_MPS
            )
        edges.append(
            Edge(
                id=_int(_get(raw, "id", w), f"{w}.id"),
                u=_int(_get(raw, "u", w), f"{w}.u"),
                v=_int(_get(raw, "v", w), f"{w}.v"),
                lanes=lanes,
                speed_limit_mps=limit_mps,
                bulge_m=_float(_get(raw, "bulge_m", w, 0.0), f"{w}.bulge_m"),
            )
        )
    road_map = RoadMap(name, tuple(nodes), tuple(edges))
    validate_road_map(road_map)
    return road_map


def save_map(road_map: RoadMap, path: str | Path) -> None:
    """Write a map as JSON (one node / edge / turn per line), atomically; a LaneMap as
    version 2."""
    d = lane_map_to_dict(road_map) if isinstance(road_map, LaneMap) else map_to_dict(road_map)
    lists = [k for k in d if isinstance(d[k], list)]
    lines = ["{"]
    lines += [f'  "{k}": {json.dumps(d[k])},' for k in d if k not in lists]
    for i, k in enumerate(lists):
        lines += _dump_records(k, d[k], last=i == len(lists) - 1)
    lines.append("}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def load_map(path: str | Path) -> RoadMap:
    """Read and validate a map file; ValueError (naming file, field, value) on bad content."""
    data = _read_json(path, "map")
    try:
        return map_from_dict(data)
    except ValueError as err:
        raise ConfigError(f"map file {str(path)!r}: {err}") from None


# --------------------------------------------------------------------------------------------
# Routes

_SEGMENT_FIELDS = (
    "s_start_m",
    "length_m",
    "curvature_1pm",
    "speed_limit_mps",
    "lanes",
    "edge_id",
    "is_junction_turn",
)
_JUNCTION_FIELDS = ("s_m", "control", "maneuver", "node_id")
_ROUTE_FIELDS = (
    "format",
    "version",
    "map_name",
    "length_m",
    "segments",
    "junctions",
    "checkpoints_m",
    "polyline_xy_m",
)


def route_to_dict(route: Route) -> dict[str, Any]:
    """The JSON-ready form of a route."""
    return {
        "format": ROUTE_FORMAT,
        "version": FORMAT_VERSION,
        "map_name": route.map_name,
        "length_m": route.length_m,
        "segments": [
            {
                "s_start_m": s.s_start_m,
                "length_m": s.length_m,
                "curvature_1pm": s.curvature_1pm,
                "speed_limit_mps": s.speed_limit_mps,
                "lanes": s.lanes,
                "edge_id": s.edge_id,
                "is_junction_turn": s.is_junction_turn,
            }
            for s in route.segments
        ],
        "junctions": [
            {"s_m": j.s_m, "control": j.control, "maneuver": j.maneuver, "node_id": j.node_id}
            for j in route.junctions
        ],
        "checkpoints_m": [float(x) for x in np.asarray(route.checkpoints_m, dtype=float)],
        "polyline_xy_m": [
            [float(x), float(y)] for x, y in np.asarray(route.polyline_xy_m, dtype=float)
        ],
    }


def route_from_dict(data: dict[str, Any]) -> Route:
    """Parse and validate a route dict; ValueError naming the field on bad content."""
    _check_keys(data, "route", _ROUTE_FIELDS)
    _check_header(data, ROUTE_FORMAT, "route")
    map_name = _get(data, "map_name", "route", "")
    if not isinstance(map_name, str):
        raise ValueError(f"map_name = {map_name!r}: expected a string")
    segments = []
    for i, raw in enumerate(
        _list(_get(data, "segments", "route"), "segments", L.MAX_ROUTE_SEGMENTS)
    ):
        w = f"segments[{i}]"
        _check_keys(raw, w, _SEGMENT_FIELDS)
        lanes = _int(_get(raw, "lanes", w), f"{w}.lanes")
        if lanes not in (1, 2):
            raise ValueError(f"{w}.lanes = {lanes!r}: allowed 1 or 2 (lanes per direction)")
        turn = _get(raw, "is_junction_turn", w, False)
        if not isinstance(turn, bool):
            raise ValueError(f"{w}.is_junction_turn = {turn!r}: expected true or false")
        segments.append(
            Segment(
                s_start_m=_float(_get(raw, "s_start_m", w), f"{w}.s_start_m"),
                length_m=_bounded(
                    _get(raw, "length_m", w), f"{w}.length_m", L.ROUTE_LENGTH_MAX_M, "m"
                ),
                curvature_1pm=_float(_get(raw, "curvature_1pm", w), f"{w}.curvature_1pm"),
                speed_limit_mps=check_speed_limit(
                    _float(_get(raw, "speed_limit_mps", w), f"{w}.speed_limit_mps"),
                    f"{w}.speed_limit_mps",
                ),
                lanes=lanes,
                edge_id=_int(_get(raw, "edge_id", w, -1), f"{w}.edge_id"),
                is_junction_turn=turn,
            )
        )
    junctions = []
    for i, raw in enumerate(
        _list(_get(data, "junctions", "route", []), "junctions", L.MAX_ROUTE_JUNCTIONS)
    ):
        w = f"junctions[{i}]"
        _check_keys(raw, w, _JUNCTION_FIELDS)
        junctions.append(
            Junction(
                s_m=_float(_get(raw, "s_m", w), f"{w}.s_m"),
                control=_choice(_get(raw, "control", w), f"{w}.control", CONTROLS),
                maneuver=_choice(_get(raw, "maneuver", w), f"{w}.maneuver", MANEUVERS),
                node_id=_int(_get(raw, "node_id", w, -1), f"{w}.node_id"),
            )
        )
    cps_raw = _list(_get(data, "checkpoints_m", "route"), "checkpoints_m", L.MAX_SECTIONS + 1)
    cps = np.array([_float(x, f"checkpoints_m[{i}]") for i, x in enumerate(cps_raw)], float)
    poly_raw = _list(
        _get(data, "polyline_xy_m", "route", []), "polyline_xy_m", L.MAX_POLYLINE_POINTS
    )
    poly = np.zeros((len(poly_raw), 2))
    for i, pt in enumerate(poly_raw):
        if not (isinstance(pt, list) and len(pt) == 2):
            raise ValueError(f"polyline_xy_m[{i}] = {_short(pt)}: expected [x_m, y_m]")
        for k in (0, 1):
            x = _float(pt[k], f"polyline_xy_m[{i}][{k}]")
            if abs(x) > L.MAP_COORD_MAX_M:
                raise ValueError(
                    f"polyline_xy_m[{i}][{k}] = {x!r}: allowed "
                    f"[-{L.MAP_COORD_MAX_M:g}, {L.MAP_COORD_MAX_M:g}] m"
                )
            poly[i, k] = x
    route = Route(tuple(segments), tuple(junctions), cps, poly, map_name)
    route.validate()
    if "length_m" in data:
        stated = _float(data["length_m"], "length_m")
        if abs(stated - route.length_m) > 1e-6:
            raise ValueError(
                f"length_m = {stated!r}: the segments end at {route.length_m} m; they must agree"
            )
    return route


def save_route(route: Route, path: str | Path) -> None:
    """Write a route as JSON (one segment / junction / point per line), atomically."""
    d = route_to_dict(route)
    lines = ["{"]
    lines += [
        f'  "{k}": {json.dumps(d[k])},'
        for k in ("format", "version", "map_name", "length_m", "checkpoints_m")
    ]
    lines += _dump_records("segments", d["segments"])
    lines += _dump_records("junctions", d["junctions"])
    lines += _dump_records("polyline_xy_m", d["polyline_xy_m"], last=True)
    lines.append("}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def load_route(path: str | Path) -> Route:
    """Read and validate a route file; ValueError (naming file, field, value) on bad content."""
    data = _read_json(path, "route")
    try:
        return route_from_dict(data)
    except ValueError as err:
        raise ConfigError(f"route file {str(path)!r}: {err}") from None


def routes_equal(a: Route, b: Route) -> bool:
    """Exact equality of two routes (``Route.__eq__`` cannot compare its numpy arrays)."""
    return (
        a.segments == b.segments
        and a.junctions == b.junctions
        and a.map_name == b.map_name
        and np.array_equal(np.asarray(a.checkpoints_m), np.asarray(b.checkpoints_m))
        and np.array_equal(
            np.asarray(a.polyline_xy_m).reshape(-1, 2), np.asarray(b.polyline_xy_m).reshape(-1, 2)
        )
    )
