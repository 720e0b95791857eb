"""Flags and parsers several commands share: ``--config FILE`` (an env config), ``--map MAP``
(the map every trip-driving command drives) and integer lists (``0-4,7``).

**The map.** Every command that drives trips takes the same ``--map`` (:func:`map_option`):
a built-in map kind (``carla-town07``, ``town07``) or the path of a map file (``map.kind =
"file"``, ``map.path = MAP``), and all default to the reproduction's map, CARLA's Town07
(:data:`DEFAULT_MAP`; the library's own ``EnvConfig`` default is unchanged). Precedence: a
``--map`` given on the command line overrides the map of a ``--config`` / experiment /
training-config file; without it, a file that has a ``map`` section keeps its map; otherwise
:data:`DEFAULT_MAP`. The flag's value reaches the command as None when it was not given (its
callback in :func:`map_option`), so the command can tell the two apart; ``--help`` shows the
default all the same.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from envs.config import ConfigError, load_config_file
from envs.map_kinds import MAP_KINDS, map_kind
from toolkit.cli.errors import fail
from toolkit.repro.options import REPRO_MAP, REPRO_MAP_KINDS

ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="env config file (JSON or TOML) with EnvConfig fields"),
]

#: The map of every trip-driving command without --map (nor a file's map): the reproduction's.
DEFAULT_MAP = REPRO_MAP
#: The built-in kinds --map names (a map file is given by its path instead of ``file``).
BUILT_IN_MAPS: tuple[str, ...] = tuple(k.name for k in MAP_KINDS if k.builder is not None)
#: Every map kind (``file`` too: a value --map refuses by name, a file is given by its path).
MAP_KINDS_ALL: tuple[str, ...] = tuple(k.name for k in MAP_KINDS)
#: The flag's name, as messages say it.
MAP_OPTION_NAME = "--map"


def _allowed_text(kinds: tuple[str, ...], files: bool) -> str:
    return ", ".join(kinds) + (" or the path of a map file" if files else "")


def map_help(kinds: tuple[str, ...] = BUILT_IN_MAPS, files: bool = True,
             config: bool = True) -> str:
    """The help text of ``--map`` (:func:`map_option`)."""
    rows = "; ".join(f"{k}: {map_kind(k).help}" for k in kinds)
    file_text = ("; or the path of a map file (`sleepcruise maps import`; map.kind = 'file')"
                 if files else "")
    default = f"{DEFAULT_MAP} ({map_kind(DEFAULT_MAP).label}, the reproduction's)"
    rule = (f"Overrides the map of a --config / experiment file; without it such a file keeps "
            f"its own map, else {default}" if config else f"Default {default}")
    return f"the map the trips drive: {rows}{file_text}. {rule}"


def map_section(value: str, flag: str = MAP_OPTION_NAME,
                kinds: tuple[str, ...] = BUILT_IN_MAPS, files: bool = True) -> dict[str, Any]:
    """The ``map`` fields of ``--map VALUE``: ``{"kind": VALUE}`` for a built-in kind,
    ``{"kind": "file", "path": VALUE}`` for a map file (read and validated here, so that a bad
    file is refused before any work); anything else exits 2 with one line naming the flag,
    the value and the allowed values."""
    if value in kinds:
        return {"kind": value}
    allowed = _allowed_text(kinds, files)
    if files and value not in MAP_KINDS_ALL and Path(value).is_file():
        from envs.maps.mapfile import load_map

        try:
            load_map(value)
        except (ConfigError, ValueError) as err:
            fail(f"{flag} = {value!r}: {err}")
        return {"kind": "file", "path": value}
    if files and value == "file":
        why = "give the map file's path itself (map.kind = 'file' follows from it)"
    elif value in MAP_KINDS_ALL or not files:
        why = "not a map this command drives"
    else:
        why = "not a map kind, nor a map file that exists"
    fail(f"{flag} = {value!r}: {why}; allowed {allowed}")


def map_option(kinds: tuple[str, ...] = BUILT_IN_MAPS, files: bool = True,
               config: bool = True) -> Any:
    """The ``--map`` option (its default is :data:`DEFAULT_MAP`, shown in ``--help``; the
    command receives None unless the flag was given). ``kinds`` / ``files``: what the command
    drives (``repro`` and ``diagnose``: the reproduction's kinds, no map files); ``config``:
    whether the command reads a file that may set the map (for the help's precedence)."""

    def given(ctx: typer.Context, param: typer.CallbackParam, value: str | None) -> str | None:
        """The value if given on the command line (validated: a bad one exits 2), None if it
        is the default (so that the command keeps a file's map, :func:`with_map`)."""
        source = ctx.get_parameter_source(param.name) if param.name else None
        if value is None or source is None or source.name == "DEFAULT":
            return None
        map_section(value, MAP_OPTION_NAME, kinds, files)
        return value

    return typer.Option(MAP_OPTION_NAME, metavar="MAP", help=map_help(kinds, files, config),
                        callback=given)


#: ``--map`` of the commands that drive any map (built-in kinds and map files).
MapOpt = Annotated[str | None, map_option()]
#: ``--map`` of the commands that drive any map and read no file that could set it.
MapOnlyOpt = Annotated[str | None, map_option(config=False)]
#: ``--map`` of the commands that drive the reproduction's maps only (no map files).
ReproMapOpt = Annotated[str | None, map_option(REPRO_MAP_KINDS, files=False, config=False)]


def map_overrides(flag: str | None) -> dict[str, Any]:
    """``{"map": ...}``: the env config overrides of ``--map`` (:data:`DEFAULT_MAP` if not
    given), for a command whose env is a dict of overrides and no file sets its map."""
    return {"map": map_section(flag or DEFAULT_MAP)}


def sets_map(data: Any) -> bool:
    """Whether the env config ``data`` (a file's dict) sets the map: it has a ``map`` section
    (whose unset fields are EnvConfig's defaults). An :class:`EnvConfig` always does."""
    from envs.config import EnvConfig

    return isinstance(data, EnvConfig) or (isinstance(data, dict) and "map" in data)


def with_map(cfg: Any, flag: str | None, keeps_map: bool,
             kinds: tuple[str, ...] = BUILT_IN_MAPS, files: bool = True) -> Any:
    """``cfg`` (an EnvConfig) on the map of the precedence: ``flag`` if given, else ``cfg``'s
    own if ``keeps_map`` (its file set the map), else :data:`DEFAULT_MAP`. The map's seed
    (``map.map_seed``) of ``cfg`` is kept: ``--map town07`` draws the config's seed."""
    from envs.config import make_env_config

    if flag is None and keeps_map:
        return cfg
    section = map_section(flag or DEFAULT_MAP, MAP_OPTION_NAME, kinds, files)
    data = cfg.model_dump(mode="json")
    data["map"] = {**data["map"], "path": None, **section}
    return make_env_config(data)


def map_line(cfg: Any) -> str:
    """``map: CARLA Town07 (map.kind = 'carla-town07')``: the map of ``cfg`` (an EnvConfig),
    as every trip-driving command prints it (``repro``'s form)."""
    m = cfg.map
    row = map_kind(m.kind)
    extra = (f", map.path = {m.path!r}" if m.kind == "file"
             else f", map.map_seed = {m.map_seed}" if row.seeded else "")
    return f"map: {row.label} (map.kind = {m.kind!r}{extra})"


def map_record(cfg: Any) -> dict[str, Any]:
    """The map of ``cfg`` for a JSON output: kind, label, and the path or seed it needs
    (:func:`envs.map_kinds.map_record`)."""
    from envs.map_kinds import map_record as record

    return record(cfg.map)


def env_config(config: Path | None, map_flag: str | None = None):
    """The env config of ``--config FILE`` (default: EnvConfig's defaults) on the map of
    ``--map`` (:func:`with_map`: the flag, else the file's map, else :data:`DEFAULT_MAP`); a
    bad file or field is one line naming the file, the key, the value and what is allowed."""
    from pydantic import ValidationError

    from envs.config import EnvConfig, make_env_config
    from toolkit.experiment import format_error

    try:
        data = load_config_file(config) if config else None
        if isinstance(data, dict):
            EnvConfig.model_validate(data)  # for the message; make_env_config builds it
        cfg = make_env_config(data)
    except ValidationError as err:
        fail(format_error(err, f"--config {config}", EnvConfig))
    except ConfigError as err:
        fail(f"--config: {err}")
    try:
        return with_map(cfg, map_flag, sets_map(data))
    except ConfigError as err:
        fail(f"{MAP_OPTION_NAME}: {err}")


def int_list(text: str, flag: str) -> list[int]:
    """'0-4,7' → [0,1,2,3,4,7]; empty or descending ranges, repeated entries and lists of more
    than :data:`toolkit.experiment.MAX_LIST_ENTRIES` are refused, naming the flag."""
    from toolkit.experiment import ExperimentError, parse_int_list

    try:
        return parse_int_list(text, flag)
    except ExperimentError as err:
        fail(str(err))
