"""Typed search spaces: each parameter is declared once, with the range the tuner searches and
the limits it may be narrowed or widened to (``--space NAME=LOW:HIGH``).

A :class:`Space` is a tuple of parameters (:class:`Float`, :class:`Int`, :class:`Choice`);
:meth:`Space.suggest` draws one value of each from an Optuna trial; :meth:`Space.override`
applies the user's ``NAME=LOW:HIGH`` / ``NAME=A,B,C`` / ``NAME=VALUE`` entries, refusing an
unknown name, an empty or inverted range, or one outside the limits with one line naming the
parameter, the value and what is allowed.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any


class SpaceError(ValueError):
    """A bad search-space entry (a ValueError: the CLI prints it as one ``error:`` line)."""


def _num(text: str, name: str, kind: type) -> float | int:
    try:
        value = kind(text) if kind is float else int(text)
    except ValueError:
        word = "an integer" if kind is int else "a number"
        raise SpaceError(f"--space {name}: {text!r} is not {word}") from None
    if kind is float and not math.isfinite(value):
        raise SpaceError(f"--space {name}: {text!r} is not a finite number")
    return value


@dataclass(frozen=True)
class Float:
    """A real parameter searched in [low, high] (log scale if ``log``; on a grid of ``step``
    from ``low`` if given); ``limits`` bound what an override may ask for."""

    name: str
    low: float
    high: float
    limits: tuple[float, float]
    log: bool = False
    step: float | None = None
    help: str = ""

    kind = "float"

    def check(self) -> Float:
        lo, hi = self.limits
        if not self.low <= self.high:
            raise SpaceError(f"--space {self.name}={self.low}:{self.high}: inverted range "
                             f"(low > high); allowed {lo} <= low <= high <= {hi}")
        if self.low == self.high:
            raise SpaceError(f"--space {self.name}={self.low}:{self.high}: empty range "
                             f"(low = high); give {self.name}={self.low} to fix it, or a range "
                             f"{lo} <= low < high <= {hi}")
        if not (lo <= self.low and self.high <= hi):
            raise SpaceError(f"--space {self.name}={self.low}:{self.high}: outside the "
                             f"allowed range {lo} <= low < high <= {hi}")
        if self.log and self.low <= 0:
            raise SpaceError(f"--space {self.name}={self.low}:{self.high}: a log-scale "
                             "range needs low > 0")
        return self

    def suggest(self, trial: Any) -> float:
        return trial.suggest_float(self.name, self.low, self.high, log=self.log, step=self.step)

    def endpoints(self) -> list[Any]:
        return [self.low, self.high]

    def describe(self) -> str:
        scale = ", log" if self.log else (f", step {self.step}" if self.step else "")
        return f"{self.low} … {self.high}{scale}"

    def parse(self, text: str) -> Float | Fixed:
        if ":" not in text:
            value = float(_num(text, self.name, float))
            lo, hi = self.limits
            if not lo <= value <= hi:
                raise SpaceError(f"--space {self.name}={text}: outside the allowed range "
                                 f"[{lo}, {hi}]")
            return Fixed(self.name, value, self.help)
        low, _, high = text.partition(":")
        if not low.strip() or not high.strip():
            raise SpaceError(f"--space {self.name}={text}: empty range; give LOW:HIGH with "
                             f"{self.limits[0]} <= LOW < HIGH <= {self.limits[1]}")
        return replace(self, low=float(_num(low, self.name, float)),
                       high=float(_num(high, self.name, float))).check()


@dataclass(frozen=True)
class Int:
    """An integer parameter searched in [low, high] (both included)."""

    name: str
    low: int
    high: int
    limits: tuple[int, int]
    log: bool = False
    help: str = ""

    kind = "int"

    def check(self) -> Int:
        lo, hi = self.limits
        if self.low > self.high:
            raise SpaceError(f"--space {self.name}={self.low}:{self.high}: inverted range "
                             f"(low > high); allowed {lo} <= low <= high <= {hi}")
        if self.low == self.high:
            raise SpaceError(f"--space {self.name}={self.low}:{self.high}: empty range "
                             f"(low = high); give {self.name}={self.low} to fix it")
        if not (lo <= self.low and self.high <= hi):
            raise SpaceError(f"--space {self.name}={self.low}:{self.high}: outside the "
                             f"allowed range {lo} <= low < high <= {hi}")
        return self

    def suggest(self, trial: Any) -> int:
        return trial.suggest_int(self.name, self.low, self.high, log=self.log)

    def endpoints(self) -> list[Any]:
        return [self.low, self.high]

    def describe(self) -> str:
        return f"{self.low} … {self.high} (integers{', log' if self.log else ''})"

    def parse(self, text: str) -> Int | Fixed:
        if ":" not in text:
            value = int(_num(text, self.name, int))
            lo, hi = self.limits
            if not lo <= value <= hi:
                raise SpaceError(f"--space {self.name}={text}: outside the allowed range "
                                 f"[{lo}, {hi}]")
            return Fixed(self.name, value, self.help)
        low, _, high = text.partition(":")
        if not low.strip() or not high.strip():
            raise SpaceError(f"--space {self.name}={text}: empty range; give LOW:HIGH with "
                             f"{self.limits[0]} <= LOW < HIGH <= {self.limits[1]}")
        return replace(self, low=int(_num(low, self.name, int)),
                       high=int(_num(high, self.name, int))).check()


@dataclass(frozen=True)
class Choice:
    """A parameter drawn from a list of values (``allowed``: every value an override may
    list; ints, floats or strings)."""

    name: str
    choices: tuple[Any, ...]
    allowed: tuple[Any, ...] | None = None
    help: str = ""

    kind = "choice"

    def check(self) -> Choice:
        if not self.choices:
            raise SpaceError(f"--space {self.name}=: empty list of choices")
        if len(set(self.choices)) != len(self.choices):
            raise SpaceError(f"--space {self.name}={','.join(map(str, self.choices))}: a "
                             "choice is repeated")
        if self.allowed is not None:
            bad = [c for c in self.choices if c not in self.allowed]
            if bad:
                raise SpaceError(f"--space {self.name}: {bad[0]!r} is not allowed; allowed "
                                 f"values: {', '.join(map(str, self.allowed))}")
        return self

    def suggest(self, trial: Any) -> Any:
        return trial.suggest_categorical(self.name, list(self.choices))

    def endpoints(self) -> list[Any]:
        return list(self.choices)

    def describe(self) -> str:
        return "one of " + ", ".join(map(str, self.choices))

    def parse(self, text: str) -> Choice | Fixed:
        like = self.allowed or self.choices
        kind = type(like[0]) if like else str
        items = [t.strip() for t in text.split(",")]
        if any(not t for t in items):
            raise SpaceError(f"--space {self.name}={text}: empty entry in the list of choices")
        values = tuple(_num(t, self.name, kind) if kind in (int, float) else t for t in items)
        new = replace(self, choices=values).check()
        return Fixed(self.name, values[0], self.help) if len(values) == 1 else new


@dataclass(frozen=True)
class Fixed:
    """A parameter held at one value (the override ``NAME=VALUE``): recorded, not searched."""

    name: str
    value: Any
    help: str = ""

    kind = "fixed"

    def check(self) -> Fixed:
        return self

    def suggest(self, trial: Any) -> Any:
        return self.value

    def endpoints(self) -> list[Any]:
        return [self.value]

    def describe(self) -> str:
        return f"fixed at {self.value}"


Param = Float | Int | Choice | Fixed


@dataclass(frozen=True)
class Space:
    """A family's search space: named, typed parameters in a fixed order."""

    params: tuple[Param, ...]
    family: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        names = [p.name for p in self.params]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise SpaceError(f"search space of {self.family or 'a family'}: parameter "
                             f"{sorted(dup)[0]!r} declared twice")
        for p in self.params:
            p.check()

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.params]

    def __getitem__(self, name: str) -> Param:
        for p in self.params:
            if p.name == name:
                return p
        raise SpaceError(f"--space {name}: unknown parameter of family {self.family!r}; "
                         f"allowed: {', '.join(self.names)}")

    def suggest(self, trial: Any) -> dict[str, Any]:
        """One value of every parameter (fixed ones too) drawn from ``trial``."""
        return {p.name: p.suggest(trial) for p in self.params}

    def searched(self) -> list[Param]:
        return [p for p in self.params if not isinstance(p, Fixed)]

    def override(self, entries: Iterable[str]) -> Space:
        """This space with the user's ``NAME=LOW:HIGH``, ``NAME=A,B`` or ``NAME=VALUE``
        entries applied (each at most once)."""
        params = {p.name: p for p in self.params}
        seen: set[str] = set()
        for entry in entries:
            name, eq, text = entry.partition("=")
            name = name.strip()
            if not eq or not name:
                raise SpaceError(f"--space {entry!r}: expected NAME=LOW:HIGH, NAME=A,B,C or "
                                 f"NAME=VALUE; parameters of {self.family!r}: "
                                 f"{', '.join(self.names)}")
            base = self[name]
            if name in seen:
                raise SpaceError(f"--space {name}: given twice; give each parameter once")
            seen.add(name)
            if isinstance(base, Fixed):
                raise SpaceError(f"--space {name}: fixed by the family; it cannot be searched")
            params[name] = base.parse(text.strip())
        return Space(tuple(params[n] for n in self.names), family=self.family)

    def grid(self) -> dict[str, list[Any]] | None:
        """The full grid if every searched parameter is a :class:`Choice` (else None)."""
        searched = self.searched()
        if not searched or not all(isinstance(p, Choice) for p in searched):
            return None
        return {p.name: list(p.choices) for p in searched}  # type: ignore[union-attr]

    def corners(self) -> list[dict[str, Any]]:
        """Points that put every parameter at each of its extreme values (the rest at their
        first endpoint): what a family validates before the study starts."""
        base = {p.name: p.endpoints()[0] for p in self.params}
        out = [dict(base)]
        for p in self.params:
            for v in p.endpoints()[1:]:
                out.append({**base, p.name: v})
        return out

    def nearest(self, point: dict[str, Any]) -> dict[str, Any] | None:
        """The searched parameters of ``point`` moved into this space: a number clipped to
        its range (and onto its grid of ``step``), a choice kept if it is one (else None: no
        such point); fixed parameters left out (the space sets them)."""
        out: dict[str, Any] = {}
        for p in self.searched():
            value = point[p.name]
            if isinstance(p, Choice):
                if value not in p.choices:
                    return None
                out[p.name] = value
                continue
            value = min(max(value, p.low), p.high)  # type: ignore[union-attr]
            step = getattr(p, "step", None)
            if step:
                value = min(p.low + round((value - p.low) / step) * step, p.high)
            out[p.name] = int(value) if isinstance(p, Int) else float(value)
        return out

    def as_dict(self) -> dict[str, str]:
        return {p.name: p.describe() for p in self.params}

    def table(self) -> list[tuple[str, str, str]]:
        """(name, range, help) rows for docs and ``--help``."""
        return [(p.name, p.describe(), p.help) for p in self.params]


def as_space(params: Sequence[Param], family: str) -> Space:
    return Space(tuple(params), family=family)
