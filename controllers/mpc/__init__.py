"""Model-predictive cruise control for the autopilot's longitudinal seat.

* :class:`OsqpMPC` (``mpc-osqp``): linear MPC of the longitudinal axis as a sparse QP in OSQP.
* :class:`CasadiMPC` (``mpc-casadi``): nonlinear MPC in CasADi, longitudinal and lateral axes.
* :class:`MpcController`, :class:`OsqpMpcController`, :class:`CasadiMpcController`: the
  :class:`controllers.base.Controller` wrappers (``act`` → level, ``low_level`` → the MPC).
* :func:`controllers.mpc.bench.bench_mpc`: closed-loop timings and solver agreement.

:data:`REGISTRY` maps the registry names to the wrapper classes (keyword options → instance).
"""

from controllers.mpc.casadi_mpc import CasadiMPC
from controllers.mpc.common import MpcBase
from controllers.mpc.controller import CasadiMpcController, MpcController, OsqpMpcController
from controllers.mpc.options import WEIGHT_NAMES, MpcOptions, weights_for_level
from controllers.mpc.osqp_mpc import OsqpMPC

REGISTRY: dict[str, type[MpcController]] = {
    "mpc-osqp": OsqpMpcController,
    "mpc-casadi": CasadiMpcController,
}

__all__ = [
    "REGISTRY",
    "WEIGHT_NAMES",
    "CasadiMPC",
    "CasadiMpcController",
    "MpcBase",
    "MpcController",
    "MpcOptions",
    "OsqpMPC",
    "OsqpMpcController",
    "weights_for_level",
]
