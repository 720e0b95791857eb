"""SUMO networks from the project's maps and routes (optional extra ``[sumo]``).

Three conversions, all through SUMO's own ``netconvert`` (``sumolib.checkBinary``):

* :func:`road_map_network` — a generated :class:`envs.maps.roadmap.RoadMap` written as SUMO plain
  nodes/edges XML (two directed edges per two-way road, lanes, speed limit, the arc as the
  shape, the arc length as the edge length) and converted; junction controls become SUMO
  junction types (:data:`NODE_TYPES`).
* :func:`route_corridor_network` — the network the SUMO backend drives on: the trip's route
  laid out as a chain of edges of exactly the route's segment lengths (so route position and
  SUMO lane position map one to one), each junction a node of its control's type with a
  one-lane exit road that traffic may turn into.
* :func:`opendrive_network` — an OpenDRIVE file (the shipped CARLA Town07) through
  ``netconvert --opendrive-files``.

SUMO's errors surface as :class:`SumoError` carrying SUMO's own message.
"""

from __future__ import annotations

import contextlib
import io
import subprocess
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from envs.maps.roadmap import RoadMap
from envs.maps.route import Route

SUMO_EXTRA_HINT = "pip install 'sleepcruise[sumo]' (eclipse-sumo, libsumo, sumolib 1.28.0)"
#: the project's junction controls as SUMO junction types (and back: :data:`CONTROL_OF_TYPE`)
NODE_TYPES = {
    "signal": "traffic_light",
    "stop": "allway_stop",
    "yield": "right_before_left",
    "none": "priority",
}
CONTROL_OF_TYPE = {v: k for k, v in NODE_TYPES.items()}
EXIT_LENGTH_M = 60.0  # the exit road at each corridor junction (m)
NETCONVERT_TIMEOUT_S = 120.0


class SumoError(RuntimeError):
    """SUMO failed; the message is SUMO's own."""


def require_sumo() -> None:
    """Raise ImportError naming the extra to install when SUMO's Python packages are missing."""
    try:
        # libsumo's import prints (to stdout) a warning on the pyarrow version, which matters
        # only to SUMO's parquet output (not used here); it would corrupt --json output
        with contextlib.redirect_stdout(io.StringIO()):
            import libsumo  # noqa: F401
        import sumolib  # noqa: F401
    except ImportError as exc:
        raise ImportError(
            f"sim.backend = 'sumo' needs the optional SUMO extra ({exc}): {SUMO_EXTRA_HINT}"
        ) from exc


def netconvert(args: list[str], out_net: Path) -> Path:
    """Run ``netconvert`` with ``args`` writing ``out_net``; SUMO's message on failure."""
    require_sumo()
    import sumolib

    binary = sumolib.checkBinary("netconvert")
    cmd = [binary, *args, "-o", str(out_net), "--no-warnings", "true"]
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=NETCONVERT_TIMEOUT_S, check=False
        )
    except subprocess.TimeoutExpired as exc:
        raise SumoError(f"netconvert timed out after {NETCONVERT_TIMEOUT_S:g} s") from exc
    if proc.returncode != 0 or not out_net.is_file():
        msg = (proc.stderr or proc.stdout).strip()
        raise SumoError(f"netconvert failed (exit {proc.returncode}): {msg}")
    return out_net


def _write(path: Path, root: str, rows: list[str]) -> Path:
    path.write_text(f"<{root}>\n" + "\n".join(rows) + f"\n</{root}>\n", encoding="utf-8")
    return path


def _shape(points: np.ndarray) -> str:
    return " ".join(f"{x:.3f},{y:.3f}" for x, y in points)


# ---------------------------------------------------------------------------------------------
# the whole generated map
def road_map_files(road_map: RoadMap, folder: Path) -> tuple[Path, Path]:
    """Plain nodes/edges XML of ``road_map`` (edge ids ``e<id>f`` u→v and ``e<id>r`` v→u)."""
    nodes = [
        f'  <node id="n{n.id}" x="{n.x_m:.3f}" y="{n.y_m:.3f}" type="{NODE_TYPES[n.control]}"/>'
        for n in road_map.nodes
    ]
    edges = []
    for e in road_map.edges:
        length = road_map.edge_length_m(e)
        for suffix, reverse, a, b in (("f", False, e.u, e.v), ("r", True, e.v, e.u)):
            pts = road_map.edge_polyline(e, 5.0, reverse, None)
            edges.append(
                f'  <edge id="e{e.id}{suffix}" from="n{a}" to="n{b}" numLanes="{e.lanes}" '
                f'speed="{e.speed_limit_mps:.4f}" length="{length:.4f}" shape="{_shape(pts)}"/>'
            )
    return (
        _write(folder / "map.nod.xml", "nodes", nodes),
        _write(folder / "map.edg.xml", "edges", edges),
    )


def road_map_network(road_map: RoadMap, folder: Path) -> Path:
    """``road_map`` converted to a SUMO network (``folder/map.net.xml``)."""
    nod, edg = road_map_files(road_map, folder)
    return netconvert(
        ["-n", str(nod), "-e", str(edg), "--no-turnarounds", "true"], folder / "map.net.xml"
    )


def opendrive_network(xodr: Path, folder: Path) -> Path:
    """An OpenDRIVE file converted with ``netconvert --opendrive-files``."""
    return netconvert(
        ["--opendrive-files", str(xodr), "--no-turnarounds", "true"], folder / "xodr.net.xml"
    )


# ---------------------------------------------------------------------------------------------
# the route corridor the backend drives on
@dataclass(frozen=True)
class Corridor:
    """The SUMO corridor of a route: edge ``r<k>`` is route segment k, from ``start_m[k]``."""

    net: Path
    edge_ids: tuple[str, ...]
    start_m: np.ndarray  # route position (m) where each edge begins
    length_m: np.ndarray
    lanes: np.ndarray  # lanes per edge
    #: per route junction: its SUMO node id, the edge index it ends, its exit edge id
    junction_node: tuple[str, ...]
    junction_edge: tuple[int, ...]
    exit_edge: tuple[str, ...]


def route_corridor_network(route: Route, folder: Path) -> Corridor:
    """The route as a straight chain of SUMO edges of exactly the segments' lengths.

    Node ``c<k>`` sits at route position of segment k's start (x = s, y = 0); a junction's
    stop line is the start of its turn segment, so its node has the junction's control type
    and an exit road ``x<j>`` (one lane, EXIT_LENGTH_M) branching off to the right. Internal
    junction links are off, so a lane position is a route position without offset.
    """
    segs = route.segments
    starts = np.array([s.s_start_m for s in segs])
    lengths = np.array([s.length_m for s in segs])
    control_at = {round(j.s_m, 6): j for j in route.junctions}
    nodes, edges = [], []
    j_node, j_edge, j_exit = [], [], []
    for k in range(len(segs) + 1):
        s = float(starts[k]) if k < len(segs) else float(route.length_m)
        jct = control_at.get(round(s, 6)) if 0 < k < len(segs) else None
        kind = NODE_TYPES[jct.control] if jct is not None else "priority"
        nodes.append(f'  <node id="c{k}" x="{s:.4f}" y="0" type="{kind}"/>')
        if jct is not None:
            j = len(j_node)
            nodes.append(f'  <node id="xe{j}" x="{s:.4f}" y="{-EXIT_LENGTH_M:.1f}"/>')
            edges.append(
                f'  <edge id="x{j}" from="c{k}" to="xe{j}" numLanes="1" '
                f'speed="{min(segs[k].speed_limit_mps, 13.9):.4f}" length="{EXIT_LENGTH_M}"/>'
            )
            j_node.append(f"c{k}")
            j_edge.append(k - 1)
            j_exit.append(f"x{j}")
    for k, seg in enumerate(segs):
        edges.append(
            f'  <edge id="r{k}" from="c{k}" to="c{k + 1}" numLanes="{seg.lanes}" '
            f'speed="{seg.speed_limit_mps:.4f}" length="{seg.length_m:.6f}"/>'
        )
    # lanes continue straight on; a left lane that ends has no connection (its traffic must
    # merge before the end, as in the built-in traffic), and the exit leaves from lane 0
    cons = []
    exits = dict(zip(j_edge, j_exit, strict=True))
    for k in range(len(segs) - 1):
        for lane in range(min(segs[k].lanes, segs[k + 1].lanes)):
            cons.append(
                f'  <connection from="r{k}" to="r{k + 1}" fromLane="{lane}" toLane="{lane}"/>'
            )
        if k in exits:
            cons.append(f'  <connection from="r{k}" to="{exits[k]}" fromLane="0" toLane="0"/>')
    nod = _write(folder / "corridor.nod.xml", "nodes", nodes)
    edg = _write(folder / "corridor.edg.xml", "edges", edges)
    con = _write(folder / "corridor.con.xml", "connections", cons)
    net = netconvert(
        [
            "-n", str(nod), "-e", str(edg), "-x", str(con),
            "--no-internal-links", "true",
            "--no-turnarounds", "true",
            "--tls.yellow.time", "3",
            "--junctions.corner-detail", "0",
        ],
        folder / "corridor.net.xml",
    )  # fmt: skip
    return Corridor(
        net=net,
        edge_ids=tuple(f"r{k}" for k in range(len(segs))),
        start_m=starts,
        length_m=lengths,
        lanes=np.array([s.lanes for s in segs], dtype=np.int64),
        junction_node=tuple(j_node),
        junction_edge=tuple(j_edge),
        exit_edge=tuple(j_exit),
    )


def vtype_xml(type_id: str, attrs: dict[str, float | str]) -> str:
    """One ``<vType>`` element."""
    body = " ".join(f"{k}={quoteattr(str(v))}" for k, v in attrs.items())
    return f'  <vType id="{type_id}" {body}/>'


def net_summary(net_file: Path) -> dict[str, object]:
    """Edges (id → length m, lanes) and junction types of a SUMO network (sumolib)."""
    import sumolib

    net = sumolib.net.readNet(str(net_file))
    edges = {
        e.getID(): (float(e.getLength()), int(e.getLaneNumber()))
        for e in net.getEdges()
        if not e.getID().startswith(":")
    }
    nodes = {n.getID(): n.getType() for n in net.getNodes()}
    return {"edges": edges, "nodes": nodes, "tls": [t.getID() for t in net.getTrafficLights()]}


def route_edges_on_map(road_map: RoadMap, route: Route) -> list[str]:
    """The map network's directed edge ids (``e<id>f|r``) the route's edge segments use."""
    by_id = {e.id: e for e in road_map.edges}
    out: list[str] = []
    segs = [s for s in route.segments if not s.is_junction_turn]
    # direction from the junction nodes before/after each edge segment
    node_seq = [j.node_id for j in route.junctions]
    for i, seg in enumerate(segs):
        e = by_id[seg.edge_id]
        if i < len(node_seq):
            forward = node_seq[i] == e.v
        else:
            forward = node_seq[i - 1] == e.u if node_seq else True
        out.append(f"e{e.id}{'f' if forward else 'r'}")
    return out
