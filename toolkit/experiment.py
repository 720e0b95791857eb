"""An evaluation as a file: controllers, traffic settings, trip seeds, env config and runner
options in one validated TOML/JSON document (``sleepcruise evaluate --experiment FILE``).

Two kinds of file are read by :func:`load_experiment`:

* an **experiment file** (TOML or JSON) with exactly the fields of :class:`Experiment`;
  unknown keys are refused (a typo must not be ignored silently), see
  ``experiments/example.toml``;
* a **manifest** (``manifest.json``, written by :func:`toolkit.runner.run_comparison`): its
  ``controllers``, ``settings``, ``seeds`` and ``env_config`` are taken, its bookkeeping
  (config id, versions, hashes, time, trip count) is ignored, so a finished run can be rerun
  exactly from what it wrote.

Every error is one line naming the file, the key, the value and what is allowed
(:class:`ExperimentError`, a :class:`ValueError`). Integer lists (``settings``, ``seeds``) may
be given as lists or as range text like ``"0-4,7"`` (:func:`parse_int_list`, also used by the
CLI's flags).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from envs.config import ConfigError, EnvConfig, load_config_file, make_env_config

#: Most entries an integer list (settings, seeds) may hold: a larger one is a typo
#: (``0-99999999``), refused before the list is built.
MAX_LIST_ENTRIES = 10_000

#: Manifest keys that are bookkeeping, not part of the experiment (ignored when rerunning).
_MANIFEST_EXPERIMENT_KEYS = ("controllers", "settings", "seeds", "env_config")


class ExperimentError(ValueError):
    """An experiment file or value is not allowed; the message is one line."""


def parse_int_list(text: str, name: str, limit: int = MAX_LIST_ENTRIES) -> list[int]:
    """``'0-4,7'`` → ``[0, 1, 2, 3, 4, 7]``: non-negative integers and ascending ranges
    ``lo-hi`` (inclusive), comma-separated, no entry twice, at most ``limit`` entries.

    Raises :class:`ExperimentError` naming ``name`` (a flag or key), the text and what is
    allowed. The size is checked before any range is expanded.
    """
    allowed = "allowed non-negative integers and ascending ranges, like 0-9 or 0,3,5"
    parts = [p.strip() for p in str(text).split(",")]
    if not any(parts):
        raise ExperimentError(f"{name} = {text!r}: empty; {allowed}")
    if any(not p for p in parts):
        raise ExperimentError(f"{name} = {text!r}: an empty entry between commas; {allowed}")
    spans: list[tuple[int, int]] = []
    for part in parts:
        lo_text, dash, hi_text = part.partition("-")
        try:
            lo = int(lo_text)
            hi = int(hi_text) if dash else lo
        except ValueError:
            raise ExperimentError(f"{name} = {text!r}: {part!r} is not an integer or a range "
                                  f"lo-hi; {allowed}") from None
        if hi < lo:
            raise ExperimentError(f"{name} = {text!r}: range {part!r} is descending or empty; "
                                  f"write it low-high, e.g. {hi}-{lo}")
        spans.append((lo, hi))
    count = sum(hi - lo + 1 for lo, hi in spans)
    if count > limit:
        raise ExperimentError(f"{name} = {text!r}: {count} entries; at most {limit} allowed")
    out = [k for lo, hi in spans for k in range(lo, hi + 1)]
    return check_int_list(out, name, limit, text)


def check_int_list(values: Sequence[Any], name: str, limit: int = MAX_LIST_ENTRIES,
                   text: str | None = None) -> list[int]:
    """``values`` as a list of distinct non-negative ints (at most ``limit``), or
    :class:`ExperimentError` naming ``name``, the value (``text``: as given), the bad entry
    and what is allowed."""
    name = f"{name} = {text if text is not None else list(values)!r}"
    out: list[int] = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ExperimentError(f"{name}: entry {v!r} is not allowed; allowed non-negative "
                                  "integers")
        out.append(int(v))
    if not out:
        raise ExperimentError(f"{name}: empty; give at least one entry")
    if len(out) > limit:
        raise ExperimentError(f"{name}: {len(out)} entries; at most {limit} allowed")
    seen: set[int] = set()
    dup = sorted({k for k in out if k in seen or seen.add(k)})
    if dup:
        raise ExperimentError(f"{name}: {', '.join(map(str, dup[:10]))} repeated; each entry "
                              "may appear once")
    return out


class RunnerOptions(BaseModel):
    """How the comparison is executed (not what is compared)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    out: Path = Field(Path("results/evaluate"), description="results folder (re-running resumes)")
    workers: int = Field(2, ge=1, le=256, description="parallel processes")
    ray: str | None = Field(None, description="Ray cluster address ('local' starts one)")
    plugins: tuple[str, ...] = Field((), description="modules that register controllers")
    keep_records: int = Field(2, ge=0, description="trip records kept, for the first N seeds")


class Experiment(BaseModel):
    """One evaluation: every controller on every (setting, seed) trip under one env config."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    controllers: tuple[str, ...] = Field(
        min_length=1, description="controller specs (`sleepcruise controllers`)"
    )
    settings: tuple[int | None, ...] = Field(
        (0, 1, 2, 3, 4), description="traffic settings; [] or 'none': the env config's own"
    )
    seeds: tuple[int, ...] = Field(tuple(range(10)), description="trip seeds")
    env_config: EnvConfig = Field(default_factory=EnvConfig, description="the env config")
    runner: RunnerOptions = Field(default_factory=RunnerOptions)

    @field_validator("controllers", mode="before")
    @classmethod
    def _specs(cls, value: Any) -> Any:
        if isinstance(value, str):
            from controllers.registry import split_specs

            return tuple(split_specs(value))
        return value

    @field_validator("settings", mode="before")
    @classmethod
    def _settings(cls, value: Any) -> Any:
        if value is None or value == "none" or (isinstance(value, list | tuple) and (
                len(value) == 0 or list(value) == [None])):
            return (None,)
        if isinstance(value, str):
            return tuple(parse_int_list(value, "settings"))
        if isinstance(value, list | tuple):
            return tuple(check_int_list(value, "settings"))
        return value

    @field_validator("seeds", mode="before")
    @classmethod
    def _seeds(cls, value: Any) -> Any:
        if isinstance(value, str):
            return tuple(parse_int_list(value, "seeds"))
        if isinstance(value, list | tuple):
            return tuple(check_int_list(value, "seeds"))
        return value


def format_error(err: ValidationError, source: str, model: type[BaseModel] | None = None,
                 keys: Mapping[str, str] | None = None) -> str:
    """The first validation error as one line: ``source: key = value: message`` (``keys``
    renames top-level keys, e.g. to the CLI flags that gave them; ``model``: the root model,
    for the allowed keys of an unknown one)."""
    keys = keys or {}
    parts = []
    for e in err.errors():
        loc = [str(p) for p in e["loc"]]
        if loc and loc[0] in keys:
            loc[0] = keys[loc[0]]
        key = ".".join(loc) or "(file)"
        msg = "unknown key" if e["type"] == "extra_forbidden" else e["msg"]
        msg = " ".join(msg.removeprefix("Value error, ").split())
        if e["type"] == "extra_forbidden":
            sub = _model_at(model or Experiment, e["loc"][:-1])
            if sub is not None:
                msg += f"; allowed keys: {', '.join(sub.model_fields)}"
        value = e.get("input")
        shown = f" = {value!r}" if not isinstance(value, dict | list) or len(repr(value)) < 80 \
            else ""
        if isinstance(value, dict) and shown:
            shown = ""
        parts.append(msg if msg.startswith(key) else f"{key}{shown}: {msg}")
    more = f" (and {len(parts) - 1} more)" if len(parts) > 1 else ""
    return f"{source}: {parts[0]}{more}" if source else f"{parts[0]}{more}"


def _model_at(model: Any, loc: Sequence[Any]) -> type[BaseModel] | None:
    """The pydantic model at a field path (for the allowed keys of an unknown key)."""
    for part in loc:
        field = getattr(model, "model_fields", {}).get(str(part))
        if field is None:
            return None
        model = field.annotation
    return model if isinstance(model, type) and issubclass(model, BaseModel) else None


def make_experiment(data: dict[str, Any], source: str = "experiment",
                    keys: Mapping[str, str] | None = None) -> Experiment:
    """Validate ``data`` into an :class:`Experiment` (specs and per-setting env configs too);
    :class:`ExperimentError` (one line naming ``source``, the key and value) otherwise.
    ``keys`` renames keys in messages (the CLI: ``{"seeds": "--seeds", ...}``)."""
    if not isinstance(data, dict):
        raise ExperimentError(f"{source}: expected a table of keys, got {type(data).__name__}")
    try:
        exp = Experiment.model_validate(data)
    except ValidationError as err:
        raise ExperimentError(format_error(err, source, Experiment, keys)) from None
    check_runnable(exp, source, keys)
    return exp


def check_runnable(exp: Experiment, source: str = "experiment",
                   keys: Mapping[str, str] | None = None) -> None:
    """Refuse, before any work, what would only fail inside a trip: unknown controllers or
    bad options, plugins that do not import, settings the env config refuses."""
    from controllers.registry import available, load_plugins, make

    keys = keys or {}
    ctrl_key, set_key = keys.get("controllers", "controllers"), keys.get("settings", "settings")
    source = f"{source}: " if source else ""

    try:
        load_plugins(list(exp.runner.plugins))
    except ValueError as err:
        raise ExperimentError(f"{source}{err}") from None
    for spec in exp.controllers:
        try:
            make(spec)
        except ValueError as err:
            text = str(err).splitlines()[0]
            if "is unknown" in text:
                text = (text.removesuffix("; available:").rstrip("; ")
                        + f"; available: {', '.join(available())}")
            raise ExperimentError(f"{source}{ctrl_key} = {spec!r}: {text}") from None
        except FileNotFoundError as err:
            raise ExperimentError(f"{source}{ctrl_key} = {spec!r}: {err}") from None
    for k in exp.settings:
        if k is None:
            continue
        try:
            make_env_config(exp.env_config, traffic__setting_index=k)
        except (ConfigError, ValueError) as err:
            allowed = _setting_bounds()
            raise ExperimentError(f"{source}{set_key}: entry {k} is not allowed ({allowed})"
                                  + ("" if allowed else f": {err}")) from None


def _setting_bounds() -> str:
    info = EnvConfig.model_fields["traffic"].annotation.model_fields["setting_index"]
    lo = hi = None
    for meta in info.metadata:
        lo = getattr(meta, "ge", lo)
        hi = getattr(meta, "le", hi)
    return f"allowed {lo}..{hi}" if lo is not None and hi is not None else ""


def is_manifest(data: dict[str, Any]) -> bool:
    """A ``manifest.json`` written by the runner (it carries ``config_id`` and ``versions``)."""
    return isinstance(data, dict) and "config_id" in data and "versions" in data


def load_experiment(path: str | Path) -> Experiment:
    """The experiment in ``path``: an experiment file (TOML/JSON) or a runner manifest."""
    p = Path(path)
    source = str(p)
    try:
        data = load_config_file(p)
    except ConfigError as err:
        raise ExperimentError(" ".join(str(err).split())) from None
    if is_manifest(data):
        data = {k: data[k] for k in _MANIFEST_EXPERIMENT_KEYS if k in data}
    return make_experiment(data, source)


def manifest_drift(path: str | Path, exp: Experiment) -> str | None:
    """Why a rerun of the manifest at ``path`` may not repeat it, or None: the env config's
    id (config text, the files it names, package version) differs from the manifest's."""
    from toolkit.runner import config_id

    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    if not is_manifest(data):
        return None
    now = config_id(exp.env_config.model_dump_json())
    if now == data["config_id"]:
        return None
    return (f"{path}: config id {data['config_id']} of the run, {now} now (a file the config "
            "names or the package version changed): the rerun may differ")


def to_dict(exp: Experiment) -> dict[str, Any]:
    """The experiment as plain JSON types (what an experiment JSON file holds)."""
    return json.loads(exp.model_dump_json())


__all__ = ["Experiment", "ExperimentError", "MAX_LIST_ENTRIES", "RunnerOptions",
           "check_int_list", "check_runnable", "format_error", "is_manifest", "load_experiment",
           "make_experiment", "manifest_drift", "parse_int_list", "to_dict"]
