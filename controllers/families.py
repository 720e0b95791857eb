"""The built-in controller families: spec name, factory entry point, help line.

One table, :data:`BUILTINS`. A family's factory is named as an entry point,
``"module:attribute"`` (the form of the ``sleepcruise.controllers`` plugin entry points), and
imported only when a spec of that family is first built (:func:`load_factory`), so listing
the families imports neither torch nor CasADi. :mod:`controllers.registry` registers every
row; no factory module imports the registry back.

A factory is ``factory(arg, options) -> Controller`` (``docs/plugins.md``): ``arg`` the text
after ``NAME:`` without ``=``, ``options`` the ``key=value`` pairs, values as strings.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from controllers.base import Controller

Factory = Callable[[str | None, dict[str, str]], "Controller"]


@dataclass(frozen=True)
class Family:
    """One built-in family: specs ``name``, ``name:ARG`` or ``name:key=value,…``."""

    name: str
    entry_point: str  # "module:attribute" of its factory
    help: str


def _ppo(policy: str) -> Family:
    return Family(
        f"ppo-{policy}",
        f"controllers.ppo.registration:make_{policy}",
        f"trained PPO agent with the {policy} network: ppo-{policy}:MODEL_DIR or a "
        f"shipped agent's name (ppo-{policy}:paper); "
        f"ppo-{policy}:path=DIR,low_level=mpc-osqp states its longitudinal seat",
    )


#: every built-in family, in registration order (:func:`controllers.registry.available`
#: lists them sorted by name)
BUILTINS: tuple[Family, ...] = (
    Family(
        "actn",
        "controllers.baselines:make_fixed_level",
        "fixed level at every checkpoint: actn:8 (paper Actn8), actn:2, …",
    ),
    Family(
        "rand",
        "controllers.baselines:make_random_level",
        "uniform random level each checkpoint (paper Rand); rand:discrete=false for [0,10]",
    ),
    Family(
        "oracle",
        "controllers.oracle:make_oracle",
        "CLAIRVOYANT bound (sees the trip's future; not a real controller): best level "
        "sequence by beam search, oracle:beam=16,levels=11,objective=reward|late",
    ),
    Family(
        "mpc-osqp",
        "controllers.mpc.registration:make_osqp",
        "linear MPC (OSQP) in the autopilot's seat: mpc-osqp:level=5,horizon=5",
    ),
    Family(
        "mpc-casadi",
        "controllers.mpc.registration:make_casadi",
        "nonlinear MPC (CasADi) with the lateral axis: mpc-casadi:level=5,horizon=5",
    ),
    _ppo("lstm"),
    _ppo("transformer"),
    _ppo("mlp"),
)

#: the families by name
BY_NAME: dict[str, Family] = {f.name: f for f in BUILTINS}


def load_factory(entry_point: str) -> Factory:
    """The factory an entry point ``"module:attribute"`` names (imports the module)."""
    module, sep, attr = entry_point.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"entry point {entry_point!r}: expected 'module:attribute'")
    obj = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


class LazyFactory:
    """A factory that imports the one its entry point names on its first call."""

    def __init__(self, entry_point: str) -> None:
        self.entry_point = entry_point
        self._factory: Factory | None = None

    def __call__(self, arg: str | None, opts: dict[str, str]) -> Controller:
        if self._factory is None:
            self._factory = load_factory(self.entry_point)
        return self._factory(arg, opts)

    def __repr__(self) -> str:
        return f"LazyFactory({self.entry_point!r})"
