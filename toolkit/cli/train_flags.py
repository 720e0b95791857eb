"""The ``train`` flags, generated from :class:`controllers.ppo.config.TrainConfig`'s fields:
each flag is a field (``--n-steps`` is ``n_steps``), its help the field's description and
default, its type the field's, an integer's floor the field's ``ge`` bound (other ranges
are checked by TrainConfig, whose message names them); nothing is restated here. Every flag
defaults to unset, so that a ``--train-config`` file's value stands unless a flag overrides
it.

``controllers.ppo`` loads torch, which ``sleepcruise --help`` or ``sleepcruise drive`` must not
wait for: :class:`LazyFlagsCommand` builds the flags when ``train`` itself is parsed or its
help is shown.
"""

from __future__ import annotations

import inspect
import types
import typing
from collections.abc import Callable
from typing import Annotated, Any, Literal

import typer
from annotated_types import Ge
from typer.core import TyperCommand

#: TrainConfig fields without a flag: given by --config (env_config) or only by a
#: --train-config file.
FILE_ONLY_FIELDS = frozenset({"env_config", "seeds", "share_features_extractor",
                              "transformer_output_scale", "vec_env", "num_threads"})
#: Floors of the command line stricter than the field's own (``--n-steps`` refuses 1).
FLAG_MIN = {"n_steps": 2}
#: What the command line adds to a field's description: how to spell the value here.
FLAG_NOTES = {
    "policy": "(or the --train-config file's)",
    "settings": "(comma-separated, e.g. 0,5,7 or 0-4; instead of --setting; ONE agent on the "
                "mixed pool: one agent per setting is --each-setting)",
    "device": "(cpu, cuda, cuda:N or mps)",
}


def _flag_type(name: str, annotation: Any) -> type:
    """The command-line type of a field: int, float, bool or str (``settings``: a str parsed
    as an integer list); TypeError for a type no flag can spell."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType) and len(args) == 1:
        annotation = args[0]
    if name == "settings" or typing.get_origin(annotation) is Literal or annotation is str:
        return str
    if annotation in (int, float, bool):
        return annotation
    raise TypeError(f"TrainConfig.{name}: no `train` flag for type {annotation!r}; add the "
                    "field to FILE_ONLY_FIELDS or teach _flag_type its type")


def flag_help(name: str) -> str:
    """A field's flag help: its description, the command line's note, its default."""
    from pydantic_core import PydanticUndefined

    from controllers.ppo.config import TrainConfig

    info = TrainConfig.model_fields[name]
    parts = [info.description or name]
    if name in FLAG_NOTES:
        parts.append(FLAG_NOTES[name])
    if info.default is not PydanticUndefined and info.default is not None:
        default = f"{info.default:g}" if isinstance(info.default, float) else info.default
        parts.append(f"(default {default})")
    return " ".join(parts)


def flag_fields() -> list[str]:
    """The TrainConfig fields that are ``train`` flags, in the field order."""
    from controllers.ppo.config import TrainConfig

    return [n for n in TrainConfig.model_fields if n not in FILE_ONLY_FIELDS]


def flag_parameter(name: str) -> inspect.Parameter:
    """The keyword parameter typer turns into the flag of field ``name`` (default unset)."""
    from controllers.ppo.config import TrainConfig

    info = TrainConfig.model_fields[name]
    kind = _flag_type(name, info.annotation)
    floor = FLAG_MIN.get(name)
    if floor is None and kind is int:
        floor = next((m.ge for m in info.metadata if isinstance(m, Ge)), None)
    option = typer.Option(help=flag_help(name), **({} if floor is None else {"min": floor}))
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=None,
                             annotation=Annotated[kind | None, option])


class LazyFlagsCommand(TyperCommand):
    """A typer command whose parameters and callback are those of the function
    ``full_command()`` returns, built on first use (a subclass sets ``full_command``); the
    command registered in the app only carries the name and the help."""

    full_command: Callable[[], Callable[..., Any]]

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._built: list[Any] | None = None
        super().__init__(*args, **kwargs)

    @property  # type: ignore[override]
    def params(self) -> list[Any]:
        """The full command's parameters (built on first access)."""
        if self._built is None:
            full = typer.Typer(add_completion=False)
            full.command(self.name)(type(self).full_command())
            real = typer.main.get_command(full)
            self._built = real.params
            self.callback = real.callback
        return self._built

    @params.setter
    def params(self, value: list[Any]) -> None:
        self._built = list(value) or None
