"""How :mod:`controllers.ppo.low_level` builds the controller of a longitudinal seat from
its spec without importing the registry.

A PPO agent drives over a low-level controller named by a spec (``mpc-osqp:horizon=6``).
Building any registered controller is the registry's job, and the registry lists the PPO
families itself, so PPO code importing it would close a cycle. Instead
:mod:`controllers.registry` hands its ``make`` and its list of names to :func:`attach` when
it is imported. Before that (a process that has not imported the registry, where nothing can
have been registered by hand) a spec is built straight from the table of built-in families,
:data:`controllers.families.BUILTINS`, as the registry would build it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

from controllers.base import Controller
from controllers.families import BY_NAME, load_factory
from controllers.specs import parse_spec, split_label

Make = Callable[[str], Controller]
Names = Callable[[], Iterable[str]]

#: the registry's (make, names) once it is imported; empty before
_ATTACHED: list[tuple[Make, Names]] = []


def attach(make: Make, names: Names) -> None:
    """Build seats with ``make(spec)`` and list the known names with ``names()`` from now
    on (:mod:`controllers.registry` calls it once, at its import)."""
    _ATTACHED[:] = [(make, names)]


def names() -> list[str]:
    """The controller names a seat spec may start with, sorted."""
    if _ATTACHED:
        return list(_ATTACHED[0][1]())
    return sorted(BY_NAME)


def build(spec: str) -> Controller:
    """The controller ``spec`` names (ValueError for an unknown name or a bad option)."""
    if _ATTACHED:
        return _ATTACHED[0][0](spec)
    label, bare = split_label(spec)
    name, arg, opts = parse_spec(bare)
    family = BY_NAME.get(name)
    if family is None:
        known = "\n  ".join(f"{f.name}: {f.help}" for f in sorted(BY_NAME.values(),
                                                                    key=lambda f: f.name))
        raise ValueError(f"controller {name!r} (spec {bare!r}) is unknown; available:\n  {known}")
    ctrl = load_factory(family.entry_point)(arg, opts)
    ctrl.spec = bare
    ctrl.label = label
    return ctrl
