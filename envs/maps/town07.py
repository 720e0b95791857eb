"""The Town07-like map generator and CARLA's Town07 map (docs/model.md#the-town07-like-map,
docs/town07.md).

:func:`generate_town07_map` draws a *Town07-like* :class:`envs.maps.roadmap.RoadMap` from a
seed (CARLA Town07: rural, about 335 × 417 m, about 31 junctions, mostly one lane per
direction, limits of 25/35/40 mph, signals at about 5 junctions, stop and yield signs at many
of the rest); :func:`carla_town07_map` reads CARLA's own Town07, converted from OpenDRIVE and
shipped as package data, as a :class:`envs.maps.lanemap.LaneMap`. They are the builders of
``map.kind`` ``town07`` and ``carla-town07`` (:mod:`envs.map_kinds`).
"""

from __future__ import annotations

import functools

import numpy as np

from envs.maps.lanemap import LaneMap
from envs.maps.mapfile import load_map
from envs.maps.roadmap import Edge, Node, RoadMap, validate_road_map
from envs.units import MPH_TO_MPS

#: Town07's posted limits (docs/model.md#the-town07-like-map), m/s.
TOWN07_LIMITS_MPS = (25.0 * MPH_TO_MPS, 35.0 * MPH_TO_MPS, 40.0 * MPH_TO_MPS)
#: Town07's extent (docs/model.md#the-town07-like-map), m.
TOWN07_SIZE_M = (335.0, 417.0)


def _grid_connected(n_nodes: int, edges: list[tuple[int, int]]) -> bool:
    """Whether nodes 0..n_nodes-1 joined by ``edges`` (node pairs) form one connected graph."""
    adj: dict[int, list[int]] = {i: [] for i in range(n_nodes)}
    for u, v in edges:
        adj[u].append(v)
        adj[v].append(u)
    seen = {0}
    todo = [0]
    while todo:
        for w in adj[todo.pop()]:
            if w not in seen:
                seen.add(w)
                todo.append(w)
    return len(seen) == n_nodes


@functools.lru_cache(maxsize=32)
def generate_town07_map(seed: int) -> RoadMap:
    """A Town07-like map, deterministic from ``seed`` (numpy ``default_rng(seed)`` only).

    A 5 × 6 jittered grid over 335 × 417 m (30 junctions). One main row and one main column
    are two-lane 40 mph roads; other roads are one lane at 25 or 35 mph. 4–7 minor roads
    are removed, keeping the graph connected and every node of degree ≥ 2; about 30 % of the
    roads are curved. Five junctions (favouring the main roads) are signalised; the other
    junctions of degree ≥ 3 get stop / yield / none as 40 / 40 / 20 % (Town07: 19 stop and
    20 yield signs over 31 junctions, i.e. about a third of all junctions each); degree-2
    bends are uncontrolled. One control per node, shared by all its approaches.
    """
    rng = np.random.default_rng(seed)
    cols, rows = 5, 6
    width_m, height_m = TOWN07_SIZE_M
    dx_m, dy_m = width_m / (cols - 1), height_m / (rows - 1)
    jitter = 0.15
    xy = np.empty((cols * rows, 2))
    for r in range(rows):
        for c in range(cols):
            x = c * dx_m + rng.uniform(-jitter, jitter) * dx_m
            y = r * dy_m + rng.uniform(-jitter, jitter) * dy_m
            xy[r * cols + c] = (min(max(x, 0.0), width_m), min(max(y, 0.0), height_m))

    main_row = int(rng.integers(1, rows - 1))
    main_col = int(rng.integers(1, cols - 1))
    pairs: list[tuple[int, int]] = []
    is_main: list[bool] = []
    for r in range(rows):
        for c in range(cols - 1):
            pairs.append((r * cols + c, r * cols + c + 1))
            is_main.append(r == main_row)
    for r in range(rows - 1):
        for c in range(cols):
            pairs.append((r * cols + c, (r + 1) * cols + c))
            is_main.append(c == main_col)

    # Remove some minor roads, keeping every degree ≥ 2 and the graph connected.
    n_remove = int(rng.integers(4, 8))
    keep = list(range(len(pairs)))
    degree = np.zeros(cols * rows, dtype=int)
    for u, v in pairs:
        degree[u] += 1
        degree[v] += 1
    removed = 0
    order = rng.permutation(len(pairs))
    for min_degree in (4, 3):  # interior roads first, so that few bends (degree 2) appear
        for k in order:
            u, v = pairs[k]
            if removed >= n_remove or is_main[k] or min(degree[u], degree[v]) < min_degree:
                continue
            if k not in keep:
                continue
            trial = [j for j in keep if j != k]
            if not _grid_connected(cols * rows, [pairs[j] for j in trial]):
                continue
            keep = trial
            degree[u] -= 1
            degree[v] -= 1
            removed += 1

    edges: list[Edge] = []
    main_incident = np.zeros(cols * rows, dtype=int)
    for new_id, k in enumerate(keep):
        u, v = pairs[k]
        chord_m = float(np.hypot(*(xy[v] - xy[u])))
        if is_main[k]:
            lanes, limit = 2, TOWN07_LIMITS_MPS[2]
            main_incident[u] += 1
            main_incident[v] += 1
        else:
            lanes = 1
            limit = TOWN07_LIMITS_MPS[int(rng.choice(2, p=[0.45, 0.55]))]
        bulge_m = 0.0
        if rng.random() < 0.3:
            max_bulge_m = (0.08 if is_main[k] else 0.15) * chord_m
            bulge_m = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.03 * chord_m, max_bulge_m))
        edges.append(Edge(new_id, u, v, lanes, float(limit), bulge_m))

    # Controls.
    controls = ["none"] * (cols * rows)
    junctions = np.flatnonzero(degree >= 3)
    weights = (1.0 + main_incident[junctions]) ** 2
    signals = rng.choice(
        junctions, size=min(5, len(junctions)), replace=False, p=weights / weights.sum()
    )
    for n in signals:
        controls[int(n)] = "signal"
    rest = [int(n) for n in rng.permutation(junctions) if controls[int(n)] == "none"]
    n_stop = n_yield = round(0.4 * len(rest))
    for i, n in enumerate(rest):
        controls[n] = "stop" if i < n_stop else ("yield" if i < n_stop + n_yield else "none")

    nodes = tuple(
        Node(i, float(xy[i, 0]), float(xy[i, 1]), controls[i]) for i in range(cols * rows)
    )
    road_map = RoadMap(f"town07-seed{seed}", nodes, tuple(edges))
    validate_road_map(road_map)
    return road_map


#: ``map.kind`` of the converted CARLA Town07 (the generated Town07-like map stays "town07").
CARLA_TOWN07_KIND = "carla-town07"
#: The shipped map: envs/data/town07/town07.json (from Town07.xodr by ``sleepcruise maps import``).
CARLA_TOWN07_FILE = ("data", "town07", "town07.json")


@functools.lru_cache(maxsize=1)
def carla_town07_map() -> LaneMap:
    """CARLA's Town07 (CC-BY, CVC / the CARLA team; envs/data/town07/ATTRIBUTION.md) as a
    :class:`envs.maps.lanemap.LaneMap`, read from the package data (no CARLA needed)."""
    from importlib.resources import as_file, files

    with as_file(files("envs").joinpath(*CARLA_TOWN07_FILE)) as path:
        road_map = load_map(path)
    if not isinstance(road_map, LaneMap):
        raise TypeError(f"{'/'.join(CARLA_TOWN07_FILE)} is not a version-2 map")
    return road_map
