"""Model-predictive cruise control for the autopilot's longitudinal seat.

* :class:`OsqpMPC` (``mpc-osqp``): linear MPC of the longitudinal axis as a sparse QP in OSQP.
* :class:`CasadiMPC` (``mpc-casadi``): nonlinear MPC in CasADi, longitudinal and lateral axes.
* :class:`MpcBase` (:mod:`controllers.mpc.base`): what both share; :mod:`.problem` the step
  problem, :mod:`.model` the prediction model, :mod:`.options` the validated options.
* :class:`MpcController`: the :class:`controllers.base.Controller` wrapper (``act`` → level,
  ``low_level`` → the MPC).

The spec factories are in :mod:`controllers.mpc.registration` (rows of
:data:`controllers.families.BUILTINS`); build one with
``controllers.registry.make("mpc-osqp:level=5")``.
"""

from controllers.mpc.base import MpcBase
from controllers.mpc.casadi_mpc import CasadiMPC, CasadiOptions
from controllers.mpc.controller import MpcController
from controllers.mpc.options import WEIGHT_NAMES, MpcOptions, weights_for_level
from controllers.mpc.osqp_mpc import OsqpMPC, OsqpOptions

__all__ = [
    "WEIGHT_NAMES",
    "CasadiMPC",
    "CasadiOptions",
    "MpcBase",
    "MpcController",
    "MpcOptions",
    "OsqpMPC",
    "OsqpOptions",
    "weights_for_level",
]
