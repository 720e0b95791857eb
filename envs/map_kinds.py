"""The built-in map kinds (``map.kind``): one table that the config, the route planner, the
CLI's help texts and the reproduction read, so a new built-in map is one row here plus the
module that builds it (docs/extending.md, "A new map").

A row names its builder as a dotted entry point (``"module:function"``), loaded only when a
trip is planned on that kind, so this leaf module imports nothing of the map code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class MapKind:
    """One built-in ``map.kind``.

    name: the value of ``map.kind``; label: what printed tables and figures call the map;
    results_suffix: appended to a reproduction's results folder (``full`` + suffix);
    help: one line for ``--help`` texts; builder: ``"module:function"`` returning the map
    (a function of the map seed when ``seeded``, of nothing otherwise); None for ``file``.
    """

    name: str
    label: str
    results_suffix: str
    help: str
    builder: str | None
    seeded: bool = False


#: Every built-in kind, in the order help texts list them.
MAP_KINDS: tuple[MapKind, ...] = (
    MapKind(
        name="carla-town07",
        label="CARLA Town07",
        results_suffix="",
        help="CARLA's Town07 converted from OpenDRIVE (shipped; the paper's world)",
        builder="envs.maps.town07:carla_town07_map",
    ),
    MapKind(
        name="town07",
        label="generated Town07-like maps (scenario family)",
        results_suffix="-generated",
        help="a generated Town07-like map drawn from map.map_seed",
        builder="envs.maps.town07:generate_town07_map",
        seeded=True,
    ),
    MapKind(
        name="file",
        label="map file",
        results_suffix="-file",
        help="a map file named by map.path (sleepcruise maps import / save_map)",
        builder=None,
    ),
)

MAP_KIND_NAMES: tuple[str, ...] = tuple(k.name for k in MAP_KINDS)


def map_kind(name: str) -> MapKind:
    """The row of ``name``; ValueError naming the allowed kinds otherwise."""
    for kind in MAP_KINDS:
        if kind.name == name:
            return kind
    raise ValueError(f"map.kind = {name!r}: allowed {list(MAP_KIND_NAMES)}")


def map_kinds_help() -> str:
    """``name: help; name: help; …`` for ``--help`` texts."""
    return "; ".join(f"{k.name}: {k.help}" for k in MAP_KINDS)


def map_record(map_config: Any) -> dict[str, Any]:
    """The map of an ``EnvConfig``'s ``map`` section for a JSON output or a benchmark's
    result: ``kind``, ``label``, and the ``path`` (a map file) or ``map_seed`` (a generated
    map) it needs. The one definition: the CLI and the benchmarks record it alike."""
    row = map_kind(map_config.kind)
    out: dict[str, Any] = {"kind": map_config.kind, "label": row.label}
    if map_config.kind == "file":
        out["path"] = map_config.path
    elif row.seeded:
        out["map_seed"] = map_config.map_seed
    return out
