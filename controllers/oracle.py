"""The clairvoyant bound: the best level sequence for one trip, found with the future known.

A beam search over the simulator's ``snapshot()``/``restore()``: from the trip's start, every
kept node (a partial level sequence and the simulator state it leads to) is extended by every
candidate level for the next section; the ``beam`` best children are kept; a node ends when
its trip ends or, for the reward objective, when the infant wakes (the paper's episode ends
there, §III-F). Exact for ``beam >= len(levels) ** (sections - 1)``; otherwise a bound found
by search, whose convergence in ``beam`` and the level grid is measured by
``sleepcruise bench oracle`` (docs/evaluation.md).

Objectives (:data:`OBJECTIVES`):

* ``reward`` — the paper's episode return: the sum of the section rewards up to and including
  the first waking section (:func:`analysis.metrics.episode_return`'s definition);
* ``late`` — the least late sequence with at most ``max_wakes`` waking sections (default 0:
  never wakes the infant); ranked by the checkpoint arrival time, since the route's
  sections are fixed, the earliest arrival at every checkpoint is the least late.

:class:`ClairvoyantOracle` (registry spec ``oracle``, e.g. ``oracle:beam=16``) replays the
bound's sequence. It sees the future — it is a bound to measure regret against, never a
controller a car could run, and it is named so in every table.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from controllers.base import Controller

Objective = Literal["reward", "late"]
OBJECTIVES: tuple[str, ...] = ("reward", "late")
#: The action grid searched by default: the paper's integer levels 0..10.
DEFAULT_LEVELS: tuple[float, ...] = tuple(float(k) for k in range(11))


class OracleOptions(BaseModel):
    """Search options of the clairvoyant bound (spec ``oracle:beam=8,levels=11,refine=3``)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    beam: int = Field(8, ge=1, le=4096, description="nodes kept per section")
    levels: int = Field(
        11, ge=2, le=101, description="candidate levels per section, evenly spaced over 0..10"
    )
    objective: Objective = Field("reward", description="reward (paper return) or late")
    max_wakes: int = Field(
        0, ge=0, le=1000, description="objective late: waking sections allowed"
    )
    refine: int = Field(
        3, ge=0, le=6, description="local-search passes after the beam, each halving the "
        "level step (0.5, 0.25, … for the default grid); 0: the beam's grid only",
    )

    def refine_steps(self) -> tuple[float, ...]:
        """The level steps of the local search: half the grid step, then halved again."""
        grid_step = 10.0 / (self.levels - 1)
        return tuple(grid_step / 2 ** (i + 1) for i in range(self.refine))

    def level_grid(self) -> tuple[float, ...]:
        """The candidate levels, ``levels`` points evenly spaced over [0, 10]."""
        return tuple(float(x) for x in np.linspace(0.0, 10.0, self.levels))


@dataclass
class _Node:
    levels: tuple[float, ...]
    snapshot: dict[str, Any] | None
    return_: float = 0.0
    arrival_s: float = 0.0
    wakes: int = 0
    done: bool = False
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Bound:
    """The best sequence found and what it achieves (on the searched env's trip)."""

    levels: tuple[float, ...]
    #: the paper's episode return of the sequence (sum of rewards to the first wake)
    episode_return: float
    #: the whole-route late rate at the sequence's last checkpoint
    late_rate: float
    wake_sections: int
    sections_simulated: int
    wall_s: float


def _score(node: _Node, opts: OracleOptions) -> tuple[float, ...]:
    """Sort key, smaller is better."""
    if opts.objective == "reward":
        return (-node.return_, node.arrival_s)
    return (max(node.wakes - opts.max_wakes, 0), node.arrival_s, -node.return_)


def _child(env: Any, parent: _Node, level: float, opts: OracleOptions) -> _Node:
    env.restore(parent.snapshot)
    # float32, as the trip loop hands actions to the env: the replay is then bit-identical
    _, reward, terminated, truncated, info = env.step(np.array([level], dtype=np.float32))
    wakes = int(info["wake_count"])  # waking sections so far in the trip
    first_wake = wakes > 0 and parent.wakes == 0
    paper_over = parent.wakes > 0  # the paper's episode ended at an earlier wake
    node = _Node(
        levels=(*parent.levels, level),
        snapshot=None,
        return_=parent.return_ + (0.0 if paper_over else float(reward)),
        arrival_s=float(info["ata_s"]),
        wakes=wakes,
        info=info,
    )
    node.done = bool(terminated or truncated) or (opts.objective == "reward" and first_wake)
    if not node.done:
        node.snapshot = env.snapshot()
    return node


def clairvoyant_bound(env: Any, options: OracleOptions | None = None) -> Bound:
    """The bound from ``env``'s current state (an unwrapped ``SleepCruiseEnv`` just reset).

    The env is left in an arbitrary state of the search; callers that go on driving it
    restore a snapshot taken before (as :class:`ClairvoyantOracle` does).
    """
    opts = options or OracleOptions()
    grid = opts.level_grid()
    t0 = time.perf_counter()
    root = _Node(levels=(), snapshot=env.snapshot())
    frontier = [root]
    finished: list[_Node] = []
    simulated = 0
    while frontier:
        children = []
        for parent in frontier:
            for level in grid:
                children.append(_child(env, parent, level, opts))
                simulated += 1
        children.sort(key=lambda n: _score(n, opts))
        finished += [c for c in children if c.done]
        frontier = [c for c in children if not c.done][: opts.beam]
    best = min(finished, key=lambda n: _score(n, opts))
    path = _path(env, root, best.levels, opts)
    simulated += len(path) - 1
    for step in opts.refine_steps():
        path, n = _refine(env, path, step, opts)
        simulated += n
    best = path[-1]
    eta_s = float(best.info["eta_s"])
    return Bound(
        levels=best.levels,
        episode_return=best.return_,
        late_rate=max((best.arrival_s - eta_s) / eta_s, 0.0),
        wake_sections=best.wakes,
        sections_simulated=simulated,
        wall_s=time.perf_counter() - t0,
    )


def _path(env: Any, start: _Node, levels: tuple[float, ...], opts: OracleOptions) -> list[_Node]:
    """The nodes along ``levels`` driven from ``start`` (``start`` first), up to the end."""
    nodes = [start]
    for level in levels:
        if nodes[-1].done:
            break
        nodes.append(_child(env, nodes[-1], level, opts))
    return nodes


def _refine(
    env: Any, path: list[_Node], step: float, opts: OracleOptions
) -> tuple[list[_Node], int]:
    """Local search around the best sequence: move one section's level by ±``step`` (within
    [0, 10]), keep the later levels, re-drive from that section, keep any improvement; sweep
    the sections until a sweep improves nothing (at most 3 sweeps). (new path, sections
    driven)."""
    simulated = 0
    for _ in range(3):
        improved = False
        k = 0
        while k < len(path) - 1:
            levels = path[-1].levels
            for delta in (step, -step):
                level = levels[k] + delta
                if not 0.0 <= level <= 10.0:
                    continue
                trial_levels = (level, *levels[k + 1:])
                tail = _path(env, path[k], trial_levels, opts)
                if not tail[-1].done:  # the old sequence ended early (a wake): finish it
                    while not tail[-1].done:
                        tail.append(_child(env, tail[-1], trial_levels[-1], opts))
                simulated += len(tail) - 1
                if _score(tail[-1], opts) < _score(path[-1], opts):
                    path = path[:k] + tail
                    improved = True
                    break
            k += 1
        if not improved:
            break
    return path, simulated


class ClairvoyantOracle(Controller):
    """Replays the clairvoyant bound's level sequence (searched at the trip's first section).

    Needs the env: the trip loop (:func:`controllers.episode.run_episode`) hands it over via
    :meth:`bind_env`. After the sequence ends (a wake ended the paper's episode) it holds the
    last level.
    """

    clairvoyant = True

    def __init__(self, options: OracleOptions | None = None) -> None:
        self.options = options or OracleOptions()
        self._env: Any = None
        self._plan: tuple[float, ...] | None = None
        self._next = 0
        self.bound: Bound | None = None

    def bind_env(self, env: Any) -> None:
        self._env = env

    def reset(self, seed: int | None = None) -> None:
        self._plan = None
        self._next = 0
        self.bound = None

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        if self._plan is None:
            if self._env is None:
                raise RuntimeError(
                    "oracle: no env bound; drive it with controllers.episode.run_episode"
                )
            start = self._env.snapshot()
            self.bound = clairvoyant_bound(self._env, self.options)
            self._env.restore(start)
            self._plan = self.bound.levels
        level = self._plan[min(self._next, len(self._plan) - 1)]
        self._next += 1
        return level


def make_oracle(arg: str | None, opts: dict[str, str]) -> Controller:
    """Registry factory: ``oracle``, ``oracle:beam=16,levels=11,objective=late,max_wakes=0``."""
    if arg is not None:
        raise ValueError(f"oracle: options are key=value, e.g. oracle:beam=16 (got {arg!r})")
    values: dict[str, Any] = {}
    for key, text in opts.items():
        if key not in OracleOptions.model_fields:
            allowed = ", ".join(OracleOptions.model_fields)
            raise ValueError(f"oracle option {key!r} is unknown; allowed: {allowed}")
        if key == "objective":
            values[key] = text
            continue
        try:
            values[key] = int(text)
        except ValueError:
            raise ValueError(f"oracle {key} = {text!r}: must be an integer") from None
    try:
        return ClairvoyantOracle(OracleOptions(**values))
    except ValidationError as err:
        e = err.errors()[0]
        name = ".".join(str(p) for p in e["loc"])
        raise ValueError(f"oracle {name} = {e.get('input')!r}: {e['msg']}") from None
