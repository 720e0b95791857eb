"""MPC options are validated like the env config: a bad spec option is refused with one
message that names the option, the value and the allowed range."""

from __future__ import annotations

import pytest

from controllers.mpc import CasadiOptions, MpcOptions, OsqpOptions
from controllers.registry import make


@pytest.mark.parametrize(
    ("spec", "parts"),
    [
        # unknown key: named, and the allowed options listed
        ("mpc-osqp:colour=3", ("mpc-osqp", "colour", "'3'", "unknown option", "horizon_s")),
        ("mpc-casadi:horizn=5", ("mpc-casadi", "horizn", "unknown option", "max_sqp_iter")),
        ("mpc-osqp:w_jerkk=1", ("jerkk", "unknown weight", "'jerk'")),
        # out-of-range horizon: the range, or the whole-number-of-periods rule
        ("mpc-osqp:horizon=0", ("horizon_s", "'0'", "(0, 20]")),
        ("mpc-osqp:horizon=25", ("horizon_s", "'25'", "(0, 20]")),
        ("mpc-casadi:horizon=0.3", ("horizon_s", "0.3", "whole number of periods", "5 to 200")),
        ("mpc-osqp:horizon=5.05", ("horizon_s", "5.05", "whole number of periods")),
        # non-number level, and out of range
        ("mpc-osqp:level=fast", ("level", "'fast'", "a number in [0, 10]")),
        ("mpc-casadi:level=11", ("level", "'11'", "[0, 10]")),
        ("mpc-osqp:level=nan", ("level", "'nan'", "[0, 10]")),
        # the solvers' own options
        ("mpc-casadi:max_sqp_iter=0", ("max_sqp_iter", "'0'", "an integer in [1, 100]")),
        ("mpc-casadi:solver=bogus", ("solver", "'bogus'", "'ipopt'")),
        ("mpc-osqp:solver=ipopt", ("solver", "unknown option")),  # CasADi's, not OSQP's
        ("mpc-osqp:wrist_form=double", ("wrist_form", "'double'", "'physical'", "'paper'")),
        ("mpc-osqp:blocking=coarse", ("blocking", "'coarse'", "'graded'", "'full'")),
        ("mpc-osqp:w_jerk=-1", ("weights['jerk']", "'-1'", "[0, 1e+06]")),
    ],
)
def test_bad_spec_option_is_refused_with_one_clear_message(spec: str, parts: tuple) -> None:
    with pytest.raises(ValueError) as err:
        make(spec)
    message = str(err.value)
    assert "\n" not in message
    for part in parts:
        assert part in message, (part, message)


def test_spec_options_are_typed() -> None:
    ctrl = make("mpc-casadi:level=8,horizon=6,period=0.2,w_jerk=2,max_sqp_iter=6,solver=ipopt")
    opts = ctrl.low_level().options
    assert isinstance(opts, CasadiOptions)
    assert (opts.level, opts.horizon_s, opts.period_s, opts.horizon_steps) == (8.0, 6.0, 0.2, 30)
    assert opts.weights == {"jerk": 2.0} and opts.weights_at(8.0)["jerk"] == 2.0
    assert (opts.max_sqp_iter, opts.solver) == (6, "ipopt")
    assert ctrl.level == 8.0
    assert isinstance(make("mpc-osqp").low_level().options, OsqpOptions)


def test_options_are_frozen_and_forbid_extras() -> None:
    opts = MpcOptions()
    assert opts.horizon_steps == 50
    with pytest.raises(ValueError):
        opts.level = 3.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="unknown option"):
        MpcOptions.from_kwargs(colour=3)
