"""Families ``mpc-osqp`` and ``mpc-casadi``: the level, the horizon and the comfort and
wake-up cost weights of :class:`controllers.mpc.options.MpcOptions`.

The ETA-slack and terminal-speed weights are left to follow the level
(:func:`controllers.mpc.options.weights_for_level`): overriding them as well would leave the
level nothing to do. A tuned point is the spec ``mpc-osqp:level=…,horizon=…,w_jerk=…,…``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from controllers.mpc.options import MIN_STEPS
from envs.vehicle.profiles import LEVEL_MAX, LEVEL_MIN
from toolkit.tuning.families import Family, NoOptions, TrialContext
from toolkit.tuning.space import Float, Space, as_space
from toolkit.tuning.trips import score_spec

#: every cost weight may be searched within these (MpcOptions allows 0 … 1e6; log scale > 0)
WEIGHT_LIMITS = (1e-4, 1e6)


def _space(name: str) -> Space:
    return as_space([
        Float("level", 0.0, 10.0, limits=(LEVEL_MIN, LEVEL_MAX),
              help="aggressiveness level: sets the ETA-slack and terminal-speed weights"),
        Float("horizon_s", 2.0, 8.0, step=0.5, limits=(MIN_STEPS * 0.1, 20.0),
              help="prediction horizon (s), in steps of 0.5 s (whole control periods)"),
        Float("w_jerk", 0.1, 10.0, log=True, limits=WEIGHT_LIMITS,
              help="weight of jerk² over the horizon (level-independent; default 1)"),
        Float("w_wrist", 0.1, 10.0, log=True, limits=WEIGHT_LIMITS,
              help="weight of wrist acceleration² (default 1)"),
        Float("w_wake_l1", 0.5, 50.0, log=True, limits=WEIGHT_LIMITS,
              help="L1 price of wrist acceleration above the wake bound (default 5)"),
        Float("w_wake_l2", 0.5, 50.0, log=True, limits=WEIGHT_LIMITS,
              help="L2 price of the same (default 5)"),
        Float("w_soft_l1", 2.0, 200.0, log=True, limits=WEIGHT_LIMITS,
              help="L1 price of comfort-envelope violations (default 20)"),
        Float("w_soft_l2", 2.0, 200.0, log=True, limits=WEIGHT_LIMITS,
              help="L2 price of the same (default 20)"),
    ], name)


def _spec_of(name: str):
    def spec(params: dict[str, Any], options: Any, run_dir: Path | None = None) -> str:
        opts = [f"level={float(params['level']):.6g}", f"horizon={float(params['horizon_s']):g}"]
        opts += [f"{k}={float(v):.6g}" for k, v in params.items() if k.startswith("w_")]
        return f"{name}:{','.join(opts)}"

    return spec


def _check_of(name: str):
    def check(space: Space, options: Any) -> None:
        from controllers.registry import make

        spec = _spec_of(name)
        for point in space.corners():
            make(spec(point, options))  # a bad option: MpcOptions's one-line message

    return check


def _score_of(name: str):
    spec = _spec_of(name)

    def score(ctx: TrialContext) -> float:
        returns = score_spec(spec(ctx.params, ctx.options), ctx.trips, ctx.objective,
                             ctx.env_config, on_trip=ctx.report)
        ctx.extra["returns"] = returns
        return float(np.mean(returns))

    return score


def default_point(options: Any = None) -> dict[str, Any]:
    """MpcOptions's defaults: level 5, its horizon, and the weights the level gives."""
    from controllers.mpc.options import MpcOptions, weights_for_level

    base = MpcOptions()
    weights = weights_for_level(base.level)
    point: dict[str, Any] = {"level": float(base.level), "horizon_s": float(base.horizon_s)}
    for p in _space("mpc").names:
        if p.startswith("w_"):
            point[p] = float(weights[p.removeprefix("w_")])
    return point


FAMILIES = tuple(
    Family(name=name, description=f"{what}: level, horizon, comfort and wake-up weights",
           space=_space(name), options=NoOptions, score=_score_of(name), spec=_spec_of(name),
           check=_check_of(name), defaults=default_point)
    for name, what in (("mpc-osqp", "the linear MPC (OSQP)"),
                       ("mpc-casadi", "the nonlinear MPC (CasADi)"))
)
