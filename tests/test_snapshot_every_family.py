"""Snapshots are exact for every built-in controller family: a trip branched from an env
snapshot (and the controller as it was then) repeats the original's every tick and section,
restored into the same env or, pickled, into a fresh env of the same configuration. The MPCs'
solver state (OSQP's scaling, ρ, warm start and iterates; CasADi's RTI linearisation point)
is part of it."""

from __future__ import annotations

import copy
import pickle
from typing import Any

import numpy as np
import pandas as pd
import pytest

from controllers.base import Controller
from controllers.families import BUILTINS
from controllers.observable import controller_info
from controllers.registry import available, make
from envs.gym.env import SleepCruiseEnv

#: a short trip (4 sections of 300 m) in traffic with signals: the MPCs stop and restart
CONFIG: dict[str, Any] = {
    "record_ticks": True,
    "sleep": {"on_wake": "continue"},
    "route": {"length_m": 1200.0},
    "traffic": {"setting_index": 1},
}
SEED = 3
#: the snapshot is taken after this many sections
SNAP_AFTER = 2
#: wall-clock columns: never reproducible
TIMING_COLUMNS = ["decision_time_s"]


def _ppo_over_mpc() -> Controller:
    """The shipped LSTM agent's policy over an ``mpc-osqp`` seat (its level changes every
    section, so the QP's weights are updated between solves); the shipped agents were trained
    over the autopilot, so this pairing is built here, not from a spec."""
    from controllers.ppo.agent import PPOController

    base = make("ppo-lstm:paper")
    return PPOController(base.model, {**base.metadata, "low_level": "mpc-osqp"})


def _untrained_mlp() -> Controller:
    """An untrained ``ppo-mlp`` agent (no mlp agent is shipped): the family's controller
    class over the autopilot, with seeded weights."""
    from controllers.ppo.agent import controller_from_model
    from controllers.ppo.model import make_model
    from controllers.ppo.training_env import make_vec_env
    from envs.config import make_env_config

    cfg = make_env_config(CONFIG)
    model = make_model("mlp", make_vec_env(cfg, seed=0), seed=0, n_steps=8)
    return controller_from_model(model, cfg, policy="mlp")


#: (id, factory): one case per registered family, plus a PPO agent over an MPC seat
CASES: list[tuple[str, Any]] = [
    ("actn", lambda: make("actn:5")),
    ("rand", lambda: make("rand:discrete=false")),
    ("mpc-osqp", lambda: make("mpc-osqp:level=5")),
    ("mpc-casadi", lambda: make("mpc-casadi:level=5")),
    ("ppo-lstm", lambda: make("ppo-lstm:paper")),
    ("ppo-transformer", lambda: make("ppo-transformer:paper")),
    ("ppo-mlp", _untrained_mlp),
    ("oracle", lambda: make("oracle:beam=2,levels=3")),
    ("ppo-lstm over mpc-osqp", _ppo_over_mpc),
]


def test_every_registered_family_is_covered() -> None:
    """Every built-in family (the registry's table; other tests register their own)."""
    families = {case_id for case_id, _ in CASES}
    builtins = {family.name for family in BUILTINS}
    assert builtins <= set(available()) and builtins <= families, sorted(builtins - families)


def _drive(ctrl: Controller, env: SleepCruiseEnv, obs: np.ndarray, info: dict[str, Any],
           sections: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """Drive ``sections`` more sections (None: to the trip's end), levels from ``ctrl``;
    the last observation and info."""
    n = 0
    while sections is None or n < sections:
        level = float(ctrl.act(obs, controller_info(ctrl, info)))
        obs, _, terminated, truncated, info = env.step(np.array([level], dtype=np.float32))
        n += 1
        if terminated or truncated:
            break
    return obs, info


def _assert_same_trip(first: Any, second: Any) -> None:
    assert first.ticks.keys() == second.ticks.keys()
    for name in first.ticks:
        np.testing.assert_array_equal(first.ticks[name], second.ticks[name], err_msg=name,
                                      strict=True)
    pd.testing.assert_frame_equal(first.sections.drop(columns=TIMING_COLUMNS),
                                  second.sections.drop(columns=TIMING_COLUMNS),
                                  check_exact=True)


@pytest.mark.parametrize("factory", [f for _, f in CASES], ids=[i for i, _ in CASES])
def test_restored_trip_repeats_every_tick(factory: Any) -> None:
    ctrl = factory()
    env = SleepCruiseEnv(CONFIG)
    env.set_low_level(ctrl.low_level())
    ctrl.bind_env(env)
    ctrl.reset(seed=SEED)
    obs, info = env.reset(seed=SEED)
    obs_snap, info_snap = _drive(ctrl, env, obs, info, SNAP_AFTER)
    snap = env.snapshot()
    # the controller as it was (its own state: a random stream, a plan); the env is shared
    ctrl_snap = copy.deepcopy(ctrl, {id(env): env})
    blob = pickle.dumps((snap, copy.deepcopy(ctrl, {id(env): None})))
    _drive(ctrl, env, obs_snap, info_snap)
    first = env.trip_record()
    assert len(first.sections) == 4 and first.ticks["time_s"].size > 1000

    env.restore(snap)  # the same env, after the original went on to the end
    _drive(copy.deepcopy(ctrl_snap, {id(env): env}), env, obs_snap, info_snap)
    _assert_same_trip(first, env.trip_record())

    fresh = SleepCruiseEnv(CONFIG)  # a fresh env of the same configuration, from a pickle
    snap_copy, ctrl_copy = pickle.loads(blob)
    ctrl_copy.bind_env(fresh)
    fresh.restore(snap_copy)
    _drive(ctrl_copy, fresh, obs_snap, info_snap)
    _assert_same_trip(first, fresh.trip_record())
