"""Flags and parsers several commands share: ``--config FILE`` (an env config) and integer
lists (``0-4,7``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from envs.config import ConfigError, load_config_file
from toolkit.cli.errors import fail

ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="env config file (JSON or TOML) with EnvConfig fields"),
]


def env_config(config: Path | None):
    """The env config of ``--config FILE`` (default: EnvConfig's defaults); a bad file or
    field is one line naming the file, the key, the value and what is allowed."""
    from pydantic import ValidationError

    from envs.config import EnvConfig, make_env_config
    from toolkit.experiment import format_error

    try:
        data = load_config_file(config) if config else None
        if isinstance(data, dict):
            EnvConfig.model_validate(data)  # for the message; make_env_config builds it
        return make_env_config(data)
    except ValidationError as err:
        fail(format_error(err, f"--config {config}", EnvConfig))
    except ConfigError as err:
        fail(f"--config: {err}")


def int_list(text: str, flag: str) -> list[int]:
    """'0-4,7' → [0,1,2,3,4,7]; empty or descending ranges, repeated entries and lists of more
    than :data:`toolkit.experiment.MAX_LIST_ENTRIES` are refused, naming the flag."""
    from toolkit.experiment import ExperimentError, parse_int_list

    try:
        return parse_int_list(text, flag)
    except ExperimentError as err:
        fail(str(err))
