"""The clairvoyant bound's search (controllers/oracle.py) against a reference copy of the simple
search it replaced, which re-drives every sequence from its section: the same bound, bit for
bit, for every objective, with fewer sections simulated.

The reference below (``_ref_*``) is the search as it stood before the prefix tree (commit
80b0b9a: every child restored from its parent's snapshot and snapshotted, the best sequence
re-driven before the local search, every trial's tail re-driven from its section), extended
only by the ``whole_route`` objective: ranked by the env's own step reward on an env whose
``reward.objective`` is ``whole_route`` (envs.gym.reward.step_reward: r − λ for a waking
section), every section counted, a node ending only at the trip's end.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from controllers.episode import run_episode
from controllers.oracle import ClairvoyantOracle, OracleOptions, clairvoyant_bound
from envs.gym.env import SleepCruiseEnv
from envs.gym.reward import objective_return

# ---- the reference: the search before the prefix tree ---------------------------------------


@dataclass
class _RefNode:
    levels: tuple[float, ...]
    snapshot: dict[str, Any] | None
    return_: float = 0.0
    arrival_s: float = 0.0
    wakes: int = 0
    done: bool = False
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class _RefBound:
    levels: tuple[float, ...]
    episode_return: float
    late_rate: float
    wake_sections: int
    sections_simulated: int


def _ref_score(node: _RefNode, opts: OracleOptions) -> tuple[float, ...]:
    if opts.objective in ("reward", "whole_route"):
        return (-node.return_, node.arrival_s)
    return (max(node.wakes - opts.max_wakes, 0), node.arrival_s, -node.return_)


def _ref_child(env: Any, parent: _RefNode, level: float, opts: OracleOptions) -> _RefNode:
    env.restore(parent.snapshot)
    _, reward, terminated, truncated, info = env.step(np.array([level], dtype=np.float32))
    wakes = int(info["wake_count"])
    first_wake = wakes > 0 and parent.wakes == 0
    paper_over = parent.wakes > 0 and opts.objective != "whole_route"
    node = _RefNode(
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


def _ref_path(env: Any, start: _RefNode, levels: tuple[float, ...],
              opts: OracleOptions) -> list[_RefNode]:
    nodes = [start]
    for level in levels:
        if nodes[-1].done:
            break
        nodes.append(_ref_child(env, nodes[-1], level, opts))
    return nodes


def _ref_refine(env: Any, path: list[_RefNode], step: float,
                opts: OracleOptions) -> tuple[list[_RefNode], int]:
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
                tail = _ref_path(env, path[k], trial_levels, opts)
                if not tail[-1].done:
                    while not tail[-1].done:
                        tail.append(_ref_child(env, tail[-1], trial_levels[-1], opts))
                simulated += len(tail) - 1
                if _ref_score(tail[-1], opts) < _ref_score(path[-1], opts):
                    path = path[:k] + tail
                    improved = True
                    break
            k += 1
        if not improved:
            break
    return path, simulated


def _ref_bound(env: Any, opts: OracleOptions) -> _RefBound:
    grid = opts.level_grid()
    root = _RefNode(levels=(), snapshot=env.snapshot())
    frontier = [root]
    finished: list[_RefNode] = []
    simulated = 0
    while frontier:
        children = []
        for parent in frontier:
            for level in grid:
                children.append(_ref_child(env, parent, level, opts))
                simulated += 1
        children.sort(key=lambda n: _ref_score(n, opts))
        finished += [c for c in children if c.done]
        frontier = [c for c in children if not c.done][: opts.beam]
    best = min(finished, key=lambda n: _ref_score(n, opts))
    path = _ref_path(env, root, best.levels, opts)
    simulated += len(path) - 1
    for step in opts.refine_steps():
        path, n = _ref_refine(env, path, step, opts)
        simulated += n
    best = path[-1]
    eta_s = float(best.info["eta_s"])
    return _RefBound(
        levels=best.levels,
        episode_return=best.return_,
        late_rate=max((best.arrival_s - eta_s) / eta_s, 0.0),
        wake_sections=best.wakes,
        sections_simulated=simulated,
    )


# ---- the comparison ----------------------------------------------------------------------

#: a 6-section trip (1800 m, checkpoints every 300 m)
ROUTE = {"route": {"length_m": 1800.0}}
CONTINUE = {**ROUTE, "sleep": {"on_wake": "continue"}}
#: a small search: 4 grid levels (steps of 10/3), 2 local-search passes
SMALL = {"beam": 3, "levels": 4, "refine": 2}
#: a price of a wake-up at which one case's bound wakes the infant and another's does not
LAMBDA = 0.1

CASES = [
    ("reward", {}, ROUTE, 5),
    ("reward", {}, CONTINUE, 2),
    ("late", {}, CONTINUE, 5),
    ("late", {"max_wakes": 1}, CONTINUE, 2),
    ("whole_route", {"wake_penalty": LAMBDA}, CONTINUE, 5),
    ("whole_route", {"wake_penalty": LAMBDA}, CONTINUE, 1),
]


def _ref_env_config(objective: str, cfg: dict) -> dict:
    if objective != "whole_route":
        return cfg
    return {**cfg, "reward": {"objective": "whole_route", "wake_penalty": LAMBDA}}


def _replay(cfg: dict, seed: int, levels) -> tuple[Any, float, float]:
    """A fresh trip driven at ``levels`` (no snapshots): its sections, its paper return
    (summed in order up to the first wake) and its whole-route return at λ = LAMBDA."""
    env = SleepCruiseEnv(config=cfg)
    env.reset(seed=seed)
    for lv in levels:
        env.step(np.array([lv], dtype=np.float32))
    sections = env.trip_record().sections
    paper = 0.0
    for r, w in zip(sections["reward"], sections["woke"], strict=True):
        paper += float(r)
        if w:
            break
    return sections, paper, objective_return(sections["reward"], sections["woke"],
                                             "whole_route", LAMBDA)


@pytest.fixture(scope="module")
def searched() -> list[dict[str, Any]]:
    out = []
    for objective, extra, cfg, seed in CASES:
        opts = OracleOptions(objective=objective, **SMALL, **extra)
        ref_env = SleepCruiseEnv(config=_ref_env_config(objective, cfg))
        ref_env.reset(seed=seed)
        ref = _ref_bound(ref_env, opts)
        # the search as the trip loop runs it: at the first section, then the replay
        oracle = ClairvoyantOracle(opts)
        ep = run_episode(oracle, SleepCruiseEnv(config=cfg), seed=seed)
        out.append({"objective": objective, "cfg": cfg, "seed": seed, "opts": opts,
                    "ref": ref, "new": oracle.bound, "driven": ep.record.sections})
    return out


def test_the_bound_is_the_reference_bit_for_bit(searched) -> None:
    for case in searched:
        ref, new, what = case["ref"], case["new"], (case["objective"], case["seed"])
        assert new.levels == ref.levels, what
        assert new.late_rate == ref.late_rate, what
        assert new.wake_sections == ref.wake_sections, what
        assert new.objective == case["objective"], what
        if case["objective"] == "whole_route":
            # the reference ranked by the env's whole-route step reward, summed in order
            assert new.objective_return == pytest.approx(ref.episode_return, abs=1e-12), what
        else:
            assert new.episode_return == ref.episode_return, what
            assert new.objective_return == new.episode_return, what


def test_the_driven_trip_is_the_references(searched) -> None:
    for case in searched:
        cfg, seed, what = case["cfg"], case["seed"], (case["objective"], case["seed"])
        sections, paper, route = _replay(cfg, seed, case["ref"].levels)
        # the trip loop drives on at the last level after a wake ended the paper's episode
        n = len(case["ref"].levels)
        assert case["driven"].iloc[:n].equals(sections.iloc[:n]), what
        assert case["new"].episode_return == paper, what
        if case["objective"] == "whole_route":
            assert len(sections) == n, "whole_route drives the whole route"
            assert case["new"].objective_return == route, what


def test_the_cases_exercise_what_they_check(searched) -> None:
    """The cases reach the local search's improvements and wake-ups; the search is cheaper."""
    grid = set(OracleOptions(**SMALL).level_grid())
    off_grid = [c for c in searched if any(lv not in grid for lv in c["new"].levels)]
    assert off_grid, "no case's bound moved off the level grid: the local search is untested"
    assert any(c["new"].wake_sections > 0 for c in searched), "no case wakes the infant"
    assert any(c["new"].wake_sections > 0 for c in searched
               if c["objective"] == "whole_route"), "no whole_route case pays for a wake-up"
    for case in searched:
        assert case["new"].sections_simulated < case["ref"].sections_simulated, case["seed"]


def test_the_paper_return_ignores_the_envs_own_objective() -> None:
    """On an env whose step reward is the whole-route one, the paper objective's bound is
    the one found on the paper env: the oracle computes its objective itself."""
    opts = OracleOptions(**SMALL)
    paper_env = SleepCruiseEnv(config=CONTINUE)
    paper_env.reset(seed=5)
    ref = _ref_bound(paper_env, opts)
    env = SleepCruiseEnv(config={**CONTINUE, "reward": {"objective": "whole_route",
                                                          "wake_penalty": 3.0}})
    env.reset(seed=5)
    new = clairvoyant_bound(env, opts)
    assert (new.levels, new.episode_return, new.late_rate, new.wake_sections) == (
        ref.levels, ref.episode_return, ref.late_rate, ref.wake_sections)


def test_a_node_without_snapshot_is_re_driven_from_its_nearest_snapshotted_ancestor() -> None:
    from controllers.oracle import _Search

    def search() -> _Search:
        env = SleepCruiseEnv(config=CONTINUE)
        env.reset(seed=5)
        return _Search(env, OracleOptions(), env.snapshot())

    s = search()
    a = s.child(s.root, 5.0)
    b = s.child(a, 7.0)
    assert s.child(s.root, 5.0) is a and s.simulated == 2  # looked up, not driven
    s.child(s.root, 2.0)  # the env leaves b
    s.drop_snapshots([])  # neither a nor b has one: going on from b re-drives root -> a -> b
    c = s.child(b, 3.0)
    assert s.simulated == 6
    fresh = search()
    x = fresh.child(fresh.child(fresh.child(fresh.root, 5.0), 7.0), 3.0)
    assert (c.arrival_s, c.return_, c.info["eps"]) == (x.arrival_s, x.return_, x.info["eps"])
    # a re-drive that disagrees with what the node recorded is refused, not used
    s.child(s.root, 1.0)  # the env leaves b again
    s.drop_snapshots([])
    b.arrival_s += 1.0
    with pytest.raises(RuntimeError, match=r"another arrival.*not deterministic"):
        s.child(b, 4.0)
