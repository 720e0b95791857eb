"""The one registration table of the MPCs: spec name → MPC class, registered once.

Specs are ``NAME`` or ``NAME:key=value,...``: ``mpc-osqp``, ``mpc-osqp:level=5,horizon=6``,
``mpc-casadi:level=8,w_jerk=2,solver=ipopt``. Option names are the fields of the MPC's
options model (:class:`controllers.mpc.options.MpcOptions` and the solver's own,
:class:`controllers.mpc.osqp_mpc.OsqpOptions`, :class:`controllers.mpc.casadi_mpc.CasadiOptions`);
``horizon`` and ``period`` stand for ``horizon_s`` and ``period_s``, and ``w_NAME=value``
overrides one cost weight (names in :data:`controllers.mpc.options.WEIGHT_NAMES`). A bad option
is refused with one message naming the option, the value and the allowed range.
"""

from __future__ import annotations

from functools import partial

from controllers.base import Controller
from controllers.mpc.base import MpcBase
from controllers.mpc.casadi_mpc import CasadiMPC
from controllers.mpc.controller import MpcController
from controllers.mpc.osqp_mpc import OsqpMPC
from controllers.registry import register

#: spec name → (MPC class, help line)
MPCS: dict[str, tuple[type[MpcBase], str]] = {
    OsqpMPC.name: (
        OsqpMPC,
        "linear MPC (OSQP) in the autopilot's seat: mpc-osqp:level=5,horizon=5",
    ),
    CasadiMPC.name: (
        CasadiMPC,
        "nonlinear MPC (CasADi) with the lateral axis: mpc-casadi:level=5,horizon=5",
    ),
}


def make_mpc(name: str, arg: str | None = None, opts: dict[str, str] | None = None) -> Controller:
    """The :class:`MpcController` a spec names (``arg``/``opts`` as the registry parses them)."""
    if arg is not None:
        raise ValueError(
            f"{name}: options are key=value, e.g. {name}:level=5,horizon=6 (got {arg!r})"
        )
    cls, _ = MPCS[name]
    options = cls.options_model.from_spec(name, opts or {})
    return MpcController(cls(options))


for _name, (_cls, _help) in MPCS.items():
    register(_name, partial(make_mpc, _name), _help)
