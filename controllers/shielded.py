"""Any controller behind the comfort shield: the spec ``shield(SPEC)`` or
``shield(SPEC):key=value,…`` (``shield(actn:6)``, ``shield(mpc-osqp:level=5):margin=0.7``).

The shield itself is part of the car's low-level seat, compiled into the simulation
(:mod:`envs.kernel.shield`; docs/model.md#comfort-shield): it filters whatever acceleration
command the seat produces — the built-in autopilot's at the level the controller chose, or an
MPC's — from the Kalman estimate only. :class:`Shielded` wraps the inner controller unchanged
(the same levels, the same low-level seat, the same randomness) and asks the trip loop
(:func:`controllers.episode.run_episode`) to switch the shield on with its options, the
fields of :class:`envs.config.ShieldConfig`.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
from pydantic import ValidationError

from controllers.base import Controller
from envs.config import ShieldConfig, format_validation_error
from envs.vehicle.longitudinal import LongitudinalController

#: ``shield(INNER)`` with optional ``:key=value,…`` after the closing parenthesis
SHIELD_SPEC = re.compile(r"^shield\((?P<inner>.+)\)(?::(?P<opts>.*))?$")


def shield_options(opts: dict[str, str], spec: str) -> ShieldConfig:
    """A spec's ``key=value`` texts as a validated :class:`ShieldConfig` (``enabled`` on);
    a bad option is one :class:`ValueError` naming it, its value and what is allowed."""
    if "enabled" in opts:
        raise ValueError(f"{spec}: option 'enabled' is implied by shield(...); leave it out")
    fields = ShieldConfig.model_fields
    values: dict[str, Any] = {"enabled": True}
    for key, text in opts.items():
        if key not in fields:
            allowed = ", ".join(k for k in fields if k != "enabled")
            raise ValueError(f"{spec}: option {key!r} is unknown; allowed options: {allowed}")
        if fields[key].annotation is bool:
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError(f"{spec}: {key} = {text!r}: allowed true or false")
            values[key] = text.lower() in ("true", "1")
        else:
            try:
                values[key] = float(text)
            except ValueError:
                raise ValueError(f"{spec}: {key} = {text!r}: allowed a number") from None
    try:
        return ShieldConfig.model_validate(values)
    except ValidationError as err:
        text = format_validation_error(err, ShieldConfig, "shield")
        raise ValueError(f"{spec}: {text}") from None


class Shielded(Controller):
    """``inner`` driving behind the comfort shield ``options``."""

    def __init__(self, inner: Controller, options: ShieldConfig) -> None:
        if not options.enabled:
            raise ValueError("Shielded: options.enabled must be True (the shield's reason to be)")
        self.inner = inner
        self.options = options
        self.clairvoyant = inner.clairvoyant

    def bind_env(self, env: Any) -> None:
        self.inner.bind_env(env)

    def reset(self, seed: int | None = None) -> None:
        self.inner.reset(seed=seed)

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        return self.inner.act(observation, info)

    def low_level(self) -> LongitudinalController | None:
        return self.inner.low_level()

    def shield(self) -> ShieldConfig:
        return self.options


def parse_shield_spec(spec: str) -> tuple[str, dict[str, str]] | None:
    """``'shield(actn:6):margin=0.7'`` → ('actn:6', {'margin': '0.7'}); None for a spec that
    is not a shield wrapper."""
    m = SHIELD_SPEC.match(spec.strip())
    if m is None:
        return None
    opts: dict[str, str] = {}
    for part in (m.group("opts") or "").split(","):
        if not part.strip():
            continue
        key, eq, value = part.partition("=")
        if not eq or not key.strip():
            raise ValueError(f"controller spec {spec!r}: shield option {part!r} is not key=value")
        opts[key.strip()] = value.strip()
    return m.group("inner").strip(), opts
