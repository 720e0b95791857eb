"""The spec factories of the MPCs: spec name → MPC class, one table.

Specs are ``NAME`` or ``NAME:key=value,...``: ``mpc-osqp``, ``mpc-osqp:level=5,horizon=6``,
``mpc-casadi:level=8,w_jerk=2,solver=ipopt``. Option names are the fields of the MPC's
options model (:class:`controllers.mpc.options.MpcOptions` and the solver's own,
:class:`controllers.mpc.osqp_mpc.OsqpOptions`, :class:`controllers.mpc.casadi_mpc.CasadiOptions`);
``horizon`` and ``period`` stand for ``horizon_s`` and ``period_s``, and ``w_NAME=value``
overrides one cost weight (names in :data:`controllers.mpc.options.WEIGHT_NAMES`). A bad option
is refused with one message naming the option, the value and the allowed range.

:func:`make_osqp` and :func:`make_casadi` are the factories of the rows ``mpc-osqp`` and
``mpc-casadi`` of :data:`controllers.families.BUILTINS` (which holds their help lines).
"""

from __future__ import annotations

from controllers.base import Controller
from controllers.mpc.base import MpcBase
from controllers.mpc.casadi_mpc import CasadiMPC
from controllers.mpc.controller import MpcController
from controllers.mpc.osqp_mpc import OsqpMPC

#: spec name → MPC class
MPCS: dict[str, type[MpcBase]] = {OsqpMPC.name: OsqpMPC, CasadiMPC.name: CasadiMPC}


def make_mpc(name: str, arg: str | None = None, opts: dict[str, str] | None = None) -> Controller:
    """The :class:`MpcController` a spec names (``arg``/``opts`` as the registry parses them)."""
    if arg is not None:
        raise ValueError(
            f"{name}: options are key=value, e.g. {name}:level=5,horizon=6 (got {arg!r})"
        )
    cls = MPCS[name]
    options = cls.options_model.from_spec(name, opts or {})
    return MpcController(cls(options))


def make_osqp(arg: str | None, opts: dict[str, str]) -> Controller:
    """``mpc-osqp:key=value,…`` → the linear MPC in the autopilot's seat."""
    return make_mpc(OsqpMPC.name, arg, opts)


def make_casadi(arg: str | None, opts: dict[str, str]) -> Controller:
    """``mpc-casadi:key=value,…`` → the nonlinear MPC in the autopilot's seat."""
    return make_mpc(CasadiMPC.name, arg, opts)
