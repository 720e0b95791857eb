"""``sleepcruise maps ...``: road maps (import OpenDRIVE networks)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

maps_app = typer.Typer(help="Road maps: import OpenDRIVE networks.", no_args_is_help=True)


@maps_app.command("import")
def maps_import_cmd(
    xodr: Annotated[Path, typer.Argument(help="an OpenDRIVE (.xodr) file")],
    out: Annotated[Path, typer.Option(help="map file to write (JSON, map format version 2)")],
    name: Annotated[str | None, typer.Option(help="map name; default: the file's stem")] = None,
) -> None:
    """Convert an OpenDRIVE road network into a map file (needs `pip install sleepcruise[carla]`);
    use it with map.kind = "file", map.path = OUT."""
    from envs.maps.mapfile import save_map
    from envs.maps.opendrive import import_opendrive

    lane_map = import_opendrive(xodr, name)
    save_map(lane_map, out)
    n_sig = len({t.node for t in lane_map.turns if t.control == "signal"})
    typer.echo(
        f"{out}: map {lane_map.name!r}: {len(lane_map.nodes)} nodes, {len(lane_map.edges)} "
        f"roads, {len(lane_map.turns)} turns, {n_sig} signalised junctions"
    )
