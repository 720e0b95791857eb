"""The controller spec grammar: ``NAME``, ``NAME:ARG``, ``NAME:key=value,…``, ``LABEL=SPEC``.

Pure parsing, no controller is built here: :mod:`controllers.registry` (which re-exports both
functions) and :mod:`controllers.ppo.low_level` read specs with it.
"""

from __future__ import annotations

import re

_LABEL = re.compile(r"^([A-Za-z][\w.+-]*)=(.+)$")


def split_label(spec: str) -> tuple[str, str]:
    """``'LSTM=ppo-lstm:DIR'`` → ('LSTM', 'ppo-lstm:DIR'); an unlabelled spec is its own label."""
    spec = spec.strip()
    m = _LABEL.match(spec)
    if m and ":" not in m.group(1):
        return m.group(1), m.group(2)
    return spec, spec


def parse_spec(spec: str) -> tuple[str, str | None, dict[str, str]]:
    """``'name:arg'`` → (name, arg, {}); ``'name:k=v,k2=v2'`` → (name, None, {k: v, …})."""
    spec = spec.strip()
    if not spec:
        raise ValueError("controller spec is empty")
    name, _, rest = spec.partition(":")
    if not rest:
        return name, None, {}
    if "=" not in rest:
        return name, rest, {}
    opts: dict[str, str] = {}
    for part in rest.split(","):
        key, eq, value = part.partition("=")
        if not eq or not key.strip():
            raise ValueError(f"controller spec {spec!r}: option {part!r} is not key=value")
        key = key.strip()
        if key in opts:
            raise ValueError(
                f"controller spec {spec!r}: option {key!r} is given twice "
                f"({key}={opts[key]!r} and {key}={value.strip()!r}); give each option once"
            )
        opts[key] = value.strip()
    return name, None, opts
