"""The clairvoyant bound: the best level sequence for one trip, found with the future known.

A beam search over the simulator's ``snapshot()``/``restore()``: from the trip's start, every
kept node (a partial level sequence and the simulator state it leads to) is extended by every
candidate level for the next section; the ``beam`` best children are kept; a node ends when
its trip ends or, for the reward objective, when the infant wakes (the paper's episode ends
there, §III-F). Exact for ``beam >= len(levels) ** (sections - 1)``; otherwise a bound found
by search, whose convergence in ``beam`` and the level grid is measured by
``sleepcruise bench oracle`` (docs/evaluation.md). A local search follows (``refine``
passes): one section's level at a time moves by ± half the grid step (then a quarter, …),
the later levels kept, and any improvement is kept.

Objectives (:data:`OBJECTIVES`):

* ``reward`` (alias ``paper``) — the paper's episode return: the sum of the section rewards up
  to and including the first waking section (:func:`analysis.metrics.episode_return`'s
  definition);
* ``late`` — the least late sequence with at most ``max_wakes`` waking sections (default 0:
  never wakes the infant); ranked by the checkpoint arrival time, since the route's
  sections are fixed, the earliest arrival at every checkpoint is the least late;
* ``whole_route`` — the whole-route return (:func:`envs.gym.reward.objective_return`): every
  section's checkpoint reward minus ``wake_penalty`` (λ, reward units) per section in which
  the infant woke, over the whole route. A node ends only at the trip's end, so the env must
  drive on after a wake-up (``sleep.on_wake = "continue"``, as the evaluation runner sets).

Every objective is computed here from the checkpoint reward R(ε) of each section (recomputed
from ``info["eps"]`` with the env's reward parameters, exactly as the env computes it) and the
section's ``woke`` flag, never from the env's step reward, which follows the env's own
``reward.objective``.

How the search saves work (the result is the same as re-driving every sequence from its
section, bit for bit; ``tests/test_oracle_reference.py`` keeps that simple search as a
reference): every section driven is a node of one prefix tree, so a sequence driven before
(the beam's best path, a local-search trial's common prefix) is looked up, not re-driven; the
env is stepped on from the state it is in when that is the parent's (a trial's tail), and
restored from a snapshot only otherwise; a beam child is snapshotted only when it can still
be among the ``beam`` best of its section (a child with ``beam`` children at least as good
before it never is), and snapshots nobody will restore are dropped after each section of the
beam and each local-search pass.

:class:`ClairvoyantOracle` (registry spec ``oracle``, e.g. ``oracle:beam=16``) replays the
bound's sequence. It sees the future — it is a bound to measure regret against, never a
controller a car could run, and it is named so in every table.
"""

from __future__ import annotations

import bisect
import contextlib
import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from controllers.base import Controller
from envs.gym.reward import DEFAULT_WAKE_PENALTY, objective_return, reward, step_reward

Objective = Literal["reward", "late", "whole_route"]
OBJECTIVES: tuple[str, ...] = ("reward", "late", "whole_route")
#: Other names accepted for an objective: the paper's return is ``reward`` here.
OBJECTIVE_ALIASES: dict[str, str] = {"paper": "reward"}
#: The action grid searched by default: the paper's integer levels 0..10.
DEFAULT_LEVELS: tuple[float, ...] = tuple(float(k) for k in range(11))


class OracleOptions(BaseModel):
    """Search options of the clairvoyant bound (spec ``oracle:beam=8,levels=11,refine=3``)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    beam: int = Field(8, ge=1, le=4096, description="nodes kept per section")
    levels: int = Field(
        11, ge=2, le=101, description="candidate levels per section, evenly spaced over 0..10"
    )
    objective: Objective = Field(
        "reward", description="reward (the paper's return; alias paper), late or whole_route"
    )
    max_wakes: int = Field(
        0, ge=0, le=1000, description="objective late: waking sections allowed"
    )
    wake_penalty: float = Field(
        DEFAULT_WAKE_PENALTY, ge=0.0, le=100.0, allow_inf_nan=False,
        description="objective whole_route: λ, the price of one waking section in reward "
        "units (on-time sections; envs.gym.reward.DEFAULT_WAKE_PENALTY)",
    )
    refine: int = Field(
        3, ge=0, le=6, description="local-search passes after the beam, each halving the "
        "level step (0.5, 0.25, … for the default grid); 0: the beam's grid only",
    )

    @field_validator("objective", mode="before")
    @classmethod
    def _alias(cls, value: Any) -> Any:
        return OBJECTIVE_ALIASES.get(value, value) if isinstance(value, str) else value

    def refine_steps(self) -> tuple[float, ...]:
        """The level steps of the local search: half the grid step, then halved again."""
        grid_step = 10.0 / (self.levels - 1)
        return tuple(grid_step / 2 ** (i + 1) for i in range(self.refine))

    def level_grid(self) -> tuple[float, ...]:
        """The candidate levels, ``levels`` points evenly spaced over [0, 10]."""
        return tuple(float(x) for x in np.linspace(0.0, 10.0, self.levels))


@dataclass(eq=False)
class _Node:
    """One driven prefix: its levels, what it achieved, and (where kept) its simulator state.

    A node of the search's prefix tree: ``children`` by the next section's level."""

    levels: tuple[float, ...]
    snapshot: dict[str, Any] | None = None
    parent: _Node | None = None
    #: the paper's return so far (rewards up to the first waking section)
    return_: float = 0.0
    #: the whole-route return so far (every reward, minus λ per waking section)
    route_return: float = 0.0
    arrival_s: float = 0.0
    wakes: int = 0
    done: bool = False
    #: this section's checkpoint reward R(ε) and wake flag (none for the root)
    reward: float = 0.0
    woke: bool = False
    info: dict[str, Any] = field(default_factory=dict)
    children: dict[float, _Node] = field(default_factory=dict)

    def path(self) -> list[_Node]:
        """The nodes from the root to this one (the root first)."""
        nodes = [self]
        while nodes[-1].parent is not None:
            nodes.append(nodes[-1].parent)
        return nodes[::-1]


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
    #: the objective searched (:data:`OBJECTIVES`)
    objective: str = "reward"
    #: the return under the objective: the paper's (``reward``, and ``late``, which ranks by
    #: lateness, not a return) or the whole-route return at λ = ``wake_penalty``
    #: (``whole_route``: :func:`envs.gym.reward.objective_return` over the sequence's
    #: sections, as the evaluation scores the replayed trip)
    objective_return: float = 0.0


def _score(node: _Node, opts: OracleOptions) -> tuple[float, ...]:
    """Sort key, smaller is better."""
    if opts.objective == "reward":
        return (-node.return_, node.arrival_s)
    if opts.objective == "whole_route":
        return (-node.route_return, node.arrival_s)
    return (max(node.wakes - opts.max_wakes, 0), node.arrival_s, -node.return_)


def _check_env(env: Any, opts: OracleOptions) -> None:
    """Refuse an env the objective cannot be searched on (ValueError naming the setting)."""
    if opts.objective == "whole_route":
        on_wake = env.config.sleep.on_wake
        if on_wake != "continue":
            raise ValueError(
                f"oracle objective = 'whole_route': the env's sleep.on_wake = {on_wake!r} ends "
                "the trip at a wake-up; allowed only 'continue' (the whole route is driven, "
                "as the evaluation runner sets)"
            )


class _Search:
    """The prefix tree of driven sections over one env, and the env's place in it."""

    def __init__(self, env: Any, opts: OracleOptions, root_snapshot: dict[str, Any]) -> None:
        self.env, self.opts = env, opts
        rc = env.config.reward
        self._eps_threshold, self._rise_rate = rc.eps_threshold, rc.rise_rate
        self.root = _Node(levels=(), snapshot=root_snapshot)
        self._at: _Node | None = self.root  # the node whose state the env holds now
        self._snapshotted: list[_Node] = []
        self.simulated = 0

    # -- the env ----------------------------------------------------------------------
    def _step(self, level: float) -> tuple[bool, dict[str, Any]]:
        # float32, as the trip loop hands actions to the env: the replay is then bit-identical
        _, _, terminated, truncated, info = self.env.step(np.array([level], dtype=np.float32))
        self.simulated += 1
        return bool(terminated or truncated), info

    def _goto(self, node: _Node) -> None:
        """Bring the env into ``node``'s state: nothing if it is there, else a restore of the
        node's snapshot, else of its nearest snapshotted ancestor and a re-drive from there."""
        if self._at is node:
            return
        if node.snapshot is not None:
            self.env.restore(node.snapshot)
            self._at = node
            return
        chain = []
        start = node
        while start is not self._at and start.snapshot is None:
            chain.append(start)
            start = start.parent  # the root always has a snapshot
        if start is not self._at:
            self.env.restore(start.snapshot)
        for n in reversed(chain):
            _, info = self._step(n.levels[-1])
            if float(info["ata_s"]) != n.arrival_s:
                raise RuntimeError(
                    "oracle: re-driving a section from a snapshot gave another arrival "
                    f"({info['ata_s']!r} s, before {n.arrival_s!r} s): the env is not "
                    "deterministic under snapshot()/restore()"
                )
            self._at = n
            self.keep(n)
        self._at = node

    def keep(self, node: _Node) -> None:
        """Snapshot ``node`` if the env holds its state (else nothing: :meth:`_goto`
        re-drives to it should anyone go on from it), unless it has one or has ended."""
        if self._at is node and node.snapshot is None and not node.done:
            node.snapshot = self.env.snapshot()
            self._snapshotted.append(node)

    def drop_snapshots(self, keep: list[_Node]) -> None:
        """Forget every snapshot but the root's and those of ``keep``."""
        kept = {id(n) for n in keep}
        still = []
        for n in self._snapshotted:
            if id(n) in kept and n.snapshot is not None:
                still.append(n)
            else:
                n.snapshot = None
        self._snapshotted = still

    # -- the tree ---------------------------------------------------------------------
    def child(self, parent: _Node, level: float) -> _Node:
        """``parent`` extended by one section at ``level``: looked up, or driven."""
        node = parent.children.get(level)
        if node is not None:
            return node
        self._goto(parent)
        ended, info = self._step(level)
        woke = bool(info["woke"])
        r = float(reward(info["eps"], self._eps_threshold, self._rise_rate))
        wakes = int(info["wake_count"])  # waking sections so far in the trip
        first_wake = wakes > 0 and parent.wakes == 0
        paper_over = parent.wakes > 0  # the paper's episode ended at an earlier wake
        node = _Node(
            levels=(*parent.levels, level),
            parent=parent,
            return_=parent.return_ + (0.0 if paper_over else r),
            route_return=parent.route_return
            + step_reward(r, woke, "whole_route", self.opts.wake_penalty),
            arrival_s=float(info["ata_s"]),
            wakes=wakes,
            reward=r,
            woke=woke,
            info=info,
        )
        node.done = ended or (self.opts.objective == "reward" and first_wake)
        parent.children[level] = node
        self._at = node
        return node

    def hopeless(self, node: _Node, incumbent: tuple[float, ...]) -> bool:
        """Whether no way on from ``node`` can rank before the score ``incumbent``: for
        ``late`` only, whose excess wake-ups and arrival time never decrease along a trip
        (a later node scores at least ``node``'s excess, and at least its arrival); the
        returns of the other objectives can still grow."""
        if self.opts.objective != "late" or node.done:
            return False
        excess = max(node.wakes - self.opts.max_wakes, 0)
        return excess > incumbent[0] or (excess == incumbent[0] and node.arrival_s > incumbent[1])

    def trial(self, start: _Node, levels: tuple[float, ...],
              incumbent: tuple[float, ...]) -> list[_Node] | None:
        """The nodes along ``levels`` from ``start`` (``start`` first) up to the trip's end
        (at the last level after ``levels`` end early); every node that goes on is
        snapshotted (a later trial may start from it). None as soon as it is
        :meth:`hopeless` against ``incumbent`` (it would not be kept)."""
        nodes = [start]
        for i in range(len(levels)):
            if nodes[-1].done:
                break
            nodes.append(self.child(nodes[-1], levels[i]))
            self.keep(nodes[-1])
            if self.hopeless(nodes[-1], incumbent):
                return None
        while not nodes[-1].done:  # the old sequence ended early (a wake): finish it
            nodes.append(self.child(nodes[-1], levels[-1]))
            self.keep(nodes[-1])
            if self.hopeless(nodes[-1], incumbent):
                return None
        return nodes

    # -- the search -------------------------------------------------------------------
    def beam(self) -> list[_Node]:
        """The beam over the level grid; the best finished node's path (the root first)."""
        opts = self.opts
        grid = opts.level_grid()
        frontier = [self.root]
        finished: list[_Node] = []
        while frontier:
            children = []
            top: list[tuple[float, ...]] = []  # the best scores of the children going on
            for parent in frontier:
                for level in grid:
                    c = self.child(parent, level)
                    children.append(c)
                    if c.done:
                        continue
                    s = _score(c, opts)
                    if any(math.isnan(x) for x in s):
                        self.keep(c)  # unordered: keep it whatever the sort does
                    elif len(top) < opts.beam or s < top[-1]:
                        # it can still be among the best (an equal score before it ranks
                        # first in the stable sort, so a child level with the worst of the
                        # ``beam`` best before it is out)
                        self.keep(c)
                        bisect.insort(top, s)
                        del top[opts.beam:]
            children.sort(key=lambda n: _score(n, opts))
            finished += [c for c in children if c.done]
            frontier = [c for c in children if not c.done][: opts.beam]
            kept = {id(c) for c in frontier}
            for c in children:  # no one goes on from a child left out
                if id(c) not in kept:
                    c.snapshot = None
        best = min(finished, key=lambda n: _score(n, opts))
        path = best.path()
        self.drop_snapshots(path)
        return path

    def refine(self, path: list[_Node], step: float) -> list[_Node]:
        """Local search around the best sequence: move one section's level by ±``step``
        (within [0, 10]), keep the later levels, drive on from that section, keep any
        improvement; sweep the sections until a sweep improves nothing (at most 3 sweeps)."""
        opts = self.opts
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
                    incumbent = _score(path[-1], opts)
                    tail = self.trial(path[k], trial_levels, incumbent)
                    if tail is not None and _score(tail[-1], opts) < incumbent:
                        path = path[:k] + tail
                        improved = True
                        break
                k += 1
            if not improved:
                break
        self.drop_snapshots(path)
        return path


def _bound(env: Any, opts: OracleOptions, root_snapshot: dict[str, Any]) -> Bound:
    _check_env(env, opts)
    t0 = time.perf_counter()
    search = _Search(env, opts, root_snapshot)
    path = search.beam()
    for step in opts.refine_steps():
        path = search.refine(path, step)
    best = path[-1]
    eta_s = float(best.info["eta_s"])
    if opts.objective == "whole_route":
        sections = path[1:]
        objective_value = objective_return([n.reward for n in sections],
                                           [n.woke for n in sections], "whole_route",
                                           opts.wake_penalty)
    else:
        objective_value = best.return_
    return Bound(
        levels=best.levels,
        episode_return=best.return_,
        late_rate=max((best.arrival_s - eta_s) / eta_s, 0.0),
        wake_sections=best.wakes,
        sections_simulated=search.simulated,
        wall_s=time.perf_counter() - t0,
        objective=opts.objective,
        objective_return=objective_value,
    )


def clairvoyant_bound(env: Any, options: OracleOptions | None = None) -> Bound:
    """The bound from ``env``'s current state (an unwrapped ``SleepCruiseEnv`` just reset).

    The env is left in an arbitrary state of the search; callers that go on driving it
    restore a snapshot taken before (as :class:`ClairvoyantOracle` does). ``whole_route``
    needs ``env.config.sleep.on_wake == "continue"`` (ValueError otherwise).
    """
    opts = options or OracleOptions()
    _check_env(env, opts)
    return _bound(env, opts, env.snapshot())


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
            _check_env(self._env, self.options)
            start = self._env.snapshot()  # where the trip goes on, with its per-tick records
            # the search branches the trip thousands of times: without the per-tick records
            # in every snapshot (a recorded trip's would hold its ticks so far, tens of MB)
            suspend = getattr(self._env, "without_tick_records", contextlib.nullcontext)
            with suspend():
                self.bound = _bound(self._env, self.options, self._env.snapshot())
            self._env.restore(start)
            self._plan = self.bound.levels
        level = self._plan[min(self._next, len(self._plan) - 1)]
        self._next += 1
        return level


#: the options parsed as a number, not an integer
_FLOAT_OPTIONS = ("wake_penalty",)


def make_oracle(arg: str | None, opts: dict[str, str]) -> Controller:
    """Registry factory: ``oracle``, ``oracle:beam=16,levels=11,objective=late,max_wakes=0``,
    ``oracle:objective=whole_route,wake_penalty=1.5``."""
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
        if key in _FLOAT_OPTIONS:
            try:
                values[key] = float(text)
            except ValueError:
                raise ValueError(
                    f"oracle {key} = {text!r}: must be a number >= 0 (reward units; default "
                    f"{DEFAULT_WAKE_PENALTY})"
                ) from None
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
        msg = e["msg"]
        if name == "objective":
            msg += f" (allowed {', '.join(OBJECTIVES)}; paper is an alias of reward)"
        raise ValueError(f"oracle {name} = {e.get('input')!r}: {msg}") from None
