"""What a tuning family is: :class:`Family` (its search space, its own options, how one
trial is scored, and the controller spec a tuned point becomes) and the
:class:`TrialContext` a trial is scored with. The registry of families is
:mod:`toolkit.tuning.registry`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from toolkit.tuning.space import Space

#: User attribute of the trial that scores a family's untuned point (:attr:`Family.defaults`).
DEFAULT_ATTR = "default"


class FamilyOptions(BaseModel):
    """Base of a family's own options (``--option KEY=VALUE``): typed, unknown keys refused."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class NoOptions(FamilyOptions):
    """A family without options."""


@dataclass
class TrialContext:
    """What a family's ``score`` gets for one trial.

    ``trips``: the validation trips (setting, seed) it must be scored on, in this order;
    ``report(step, value, last=False)`` records an intermediate value, charges the CPU spent
    so far and raises :class:`optuna.TrialPruned` when the pruner (or the spent budget, except
    at the ``last`` value, the trial's result) says so;
    ``work_dir``: a folder of its own (PPO trains there).
    """

    trial: Any
    params: dict[str, Any]
    options: Any
    trips: tuple[tuple[int, int], ...]
    objective: str
    env_config: Any
    work_dir: Path
    seed: int
    report: Callable[..., None]
    progress: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Family:
    """One tuning family.

    ``score(ctx) -> float``: the trial's value (mean validation return, higher is better);
    ``spec(params, options, run_dir)``: the controller spec of a tuned point (``run_dir``: the
    folder a PPO agent was trained in); ``check(space, options)``: refuse a space the family
    cannot build (raise ValueError naming the parameter); ``final(ctx) -> dict``: retrain or
    re-evaluate the winner once (default: score again on ``ctx.trips``).
    ``exhaustive``: search the whole grid (GridSampler) instead of TPE; ``prunable``: whether
    the pruner may stop its trials early; ``defaults(options) -> dict``: the family's untuned
    point (every parameter at its default), the study's first trial
    (:func:`toolkit.tuning.study.enqueue_defaults`).
    """

    name: str
    description: str
    space: Space
    options: type[FamilyOptions]
    score: Callable[[TrialContext], float]
    spec: Callable[[dict[str, Any], Any, Path | None], str]
    check: Callable[[Space, Any], None] = lambda space, options: None
    final: Callable[[TrialContext], dict[str, Any]] | None = None
    exhaustive: bool = False
    prunable: bool = True
    config: Callable[[dict[str, Any], Any, int], dict[str, Any]] | None = None
    defaults: Callable[[Any], dict[str, Any]] | None = None

    def make_options(self, entries: dict[str, Any] | list[str] | tuple[str, ...]) -> Any:
        """The family's options from ``KEY=VALUE`` texts (or a dict); a bad one is one line
        naming the option, the value and what is allowed."""
        if isinstance(entries, dict):
            data = dict(entries)
        else:
            data = {}
            for entry in entries:
                key, eq, value = entry.partition("=")
                if not eq or not key.strip():
                    raise ValueError(f"--option {entry!r}: expected KEY=VALUE; options of "
                                     f"{self.name!r}: {', '.join(self.options.model_fields)}")
                if key.strip() in data:
                    raise ValueError(f"--option {key.strip()}: given twice")
                data[key.strip()] = value.strip()
        try:
            return self.options.model_validate(data)
        except ValidationError as err:
            lines = []
            for e in err.errors():
                name = ".".join(str(p) for p in e["loc"])
                if e["type"] == "extra_forbidden":
                    known = ", ".join(self.options.model_fields) or "none"
                    lines.append(f"--option {name}={e.get('input')!r}: unknown option of "
                                 f"family {self.name!r}; allowed: {known}")
                else:
                    msg = e["msg"].removeprefix("Value error, ")
                    lines.append(f"--option {name}={e.get('input')!r}: {msg}")
            raise ValueError("; ".join(lines)) from None
