"""Registry entries ``mpc-osqp`` and ``mpc-casadi`` (options ``key=value``, comma-separated).

Examples: ``mpc-osqp``, ``mpc-osqp:level=5,horizon=6``, ``mpc-casadi:level=8,w_jerk=2``.
Option names are those of :class:`controllers.mpc.options.MpcOptions` (``horizon`` and
``period`` stand for ``horizon_s`` and ``period_s``); ``w_NAME=value`` overrides one cost
weight (names in :data:`controllers.mpc.options.WEIGHT_NAMES`).
"""

from __future__ import annotations

from typing import Any

from controllers.base import Controller
from controllers.registry import register

ALIASES = {"horizon": "horizon_s", "period": "period_s"}
TEXT_OPTIONS = ("wrist_form",)


def parse_mpc_options(name: str, arg: str | None, opts: dict[str, str]) -> dict[str, Any]:
    """Spec options → keyword options of the MPC (values checked by MpcOptions)."""
    if arg is not None:
        raise ValueError(f"{name}: options are key=value, e.g. {name}:level=5,horizon=6 "
                         f"(got {arg!r})")
    kw: dict[str, Any] = {}
    weights: dict[str, float] = {}
    for key, text in opts.items():
        key = ALIASES.get(key, key)
        if key in TEXT_OPTIONS:
            kw[key] = text
            continue
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"{name} option {key} = {text!r}: must be a number") from None
        if key.startswith("w_"):
            weights[key[2:]] = value
        else:
            kw[key] = value
    if weights:
        kw["weights"] = weights
    return kw


def _factory(name: str):
    def make(arg: str | None, opts: dict[str, str]) -> Controller:
        from controllers.mpc import REGISTRY

        kw = parse_mpc_options(name, arg, opts)
        try:
            return REGISTRY[name](**kw)
        except TypeError as err:  # an option the MPC does not take
            raise ValueError(f"{name}: {err}") from None

    return make


register("mpc-osqp", _factory("mpc-osqp"),
         "linear MPC (OSQP) in the autopilot's seat: mpc-osqp:level=5,horizon=5")
register("mpc-casadi", _factory("mpc-casadi"),
         "nonlinear MPC (CasADi) with the lateral axis: mpc-casadi:level=5,horizon=5")
