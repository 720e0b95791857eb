"""The longitudinal seat under a PPO agent ("RL over MPC", issue 12): which low-level
controller turns the agent's level into driving.

The agent chooses an aggressiveness level per route section (the high-level seat). By
default the autopilot drives it; with ``low_level`` a controller spec such as ``mpc-osqp`` or
``mpc-casadi:horizon=6`` the MPC sits in the autopilot's longitudinal seat instead, in
training (:mod:`controllers.ppo.training_env`) and in evaluation
(:class:`controllers.ppo.agent.PPOController.low_level`). The MPC plans at the level in
force in each section, which is the level the agent chose (the env passes it as
``ctx.level``; :mod:`controllers.mpc.problem`), so the spec must not fix a ``level`` itself.

A spec is validated here once (config time) by building it: it must name a controller with
a low level (:meth:`controllers.base.Controller.low_level`). Specs are built through
:mod:`controllers.seats` (the registry's ``make`` once the registry is imported, the table
of built-in families before), so this module does not import the registry, which lists the
PPO families itself.
"""

from __future__ import annotations

from typing import Any

from controllers import seats
from controllers.specs import parse_spec, split_label
from envs.vehicle.longitudinal import LongitudinalController

#: what names the autopilot (no low-level controller) where a spec is expected
AUTOPILOT_NAMES: frozenset[str] = frozenset({"autopilot", "none"})
#: examples for error messages
EXAMPLES = "'mpc-osqp', 'mpc-casadi', 'mpc-osqp:horizon=6,w_jerk=2'"


def _build(spec: str) -> Any:
    """The controller ``spec`` builds (:func:`controllers.seats.build`)."""
    return seats.build(spec)


def _registered() -> list[str]:
    return seats.names()


def check_low_level(spec: str | None) -> str | None:
    """The normalised low-level spec (None: the autopilot), or ValueError saying why not.

    ``None``, ``""``, ``"autopilot"`` and ``"none"`` mean the autopilot. Otherwise ``spec``
    must build (registry) a controller whose ``low_level()`` is not None, without a ``level``
    option (the agent chooses the level) and without a label.
    """
    if spec is None:
        return None
    if not isinstance(spec, str):
        raise ValueError(f"must be None or a controller spec string such as {EXAMPLES}")
    text = spec.strip()
    if text.lower() in AUTOPILOT_NAMES or not text:
        return None
    label, bare = split_label(text)
    if label != bare:
        raise ValueError(f"a low-level spec takes no label ({label!r}=…); give {bare!r}")
    name, _, opts = parse_spec(bare)
    known = _registered()
    if name not in known:
        mpcs = [k for k in known if k.startswith("mpc-")]
        raise ValueError(f"controller {name!r} is unknown; allowed: a controller with a low "
                         f"level, e.g. {', '.join(mpcs) or EXAMPLES}, or None for the "
                         f"autopilot (registered: {', '.join(known)})")
    if "level" in opts:
        raise ValueError("the agent chooses the level of each section, the MPC plans at it: "
                         f"drop level={opts['level']} from the spec")
    try:
        ctrl = _build(bare)
    except ValueError as err:
        raise ValueError(f"not a controller spec the registry builds: {err}") from None
    if ctrl.low_level() is None:
        raise ValueError(f"controller {bare!r} has no low-level (longitudinal) controller; "
                         f"allowed: an MPC spec such as {EXAMPLES}, or None for the autopilot")
    return bare


def make_low_level(spec: str | None) -> LongitudinalController | None:
    """A fresh low-level controller for a spec :func:`check_low_level` accepted (None or an
    autopilot name: None)."""
    if spec is None or spec.strip().lower() in AUTOPILOT_NAMES or not spec.strip():
        return None
    return _build(spec.strip()).low_level()


def describe(spec: str | None) -> str:
    """``spec`` for messages: the spec, or ``'autopilot'``."""
    return "autopilot" if spec is None else repr(spec)


def same_low_level(a: str | None, b: str | None) -> bool:
    """Whether two specs seat the same controller: same class and equal options (so
    ``mpc-osqp`` equals ``mpc-osqp:horizon=5``, the default horizon)."""
    a, b = check_low_level(a), check_low_level(b)
    if a is None or b is None:
        return a is b
    la, lb = _build(a).low_level(), _build(b).low_level()
    if type(la) is not type(lb):
        return False
    oa, ob = getattr(la, "options", None), getattr(lb, "options", None)
    return oa == ob if oa is not None or ob is not None else a == b


def spec_from_options(opts: dict[str, str]) -> str | None:
    """The low-level spec of a registry spec's options, popped from ``opts``.

    ``low_level=mpc-osqp`` names it; the options after ``low_level`` are its own
    (``ppo-lstm:path=DIR,low_level=mpc-osqp,horizon=6`` → ``mpc-osqp:horizon=6``; also
    ``low_level=mpc-osqp:horizon=6``). Returns None when ``opts`` has no ``low_level``.
    """
    if "low_level" not in opts:
        return None
    keys = list(opts)
    after = keys[keys.index("low_level") + 1:]
    value = opts.pop("low_level")
    extra = [f"{k}={opts.pop(k)}" for k in after if k != "path"]
    if not extra:
        return value
    return value + ("," if ":" in value else ":") + ",".join(extra)
