"""Build controllers from short spec strings: ``actn:8``, ``rand``, ``mpc-osqp:level=5``, ….

A spec is ``NAME`` or ``NAME:ARG`` or ``NAME:key=value,key=value``, optionally labelled
``LABEL=SPEC`` (``LSTM=ppo-lstm:runs/lstm``): the label names the controller in tables and
figures. Users register their own
controllers from their own module (``register("mine", factory)``) and load that module with
the CLI's ``--plugin MODULE`` or the entry-point group ``sleepcruise.controllers``.

The built-in families are one table, :data:`controllers.families.BUILTINS` (name, factory
entry point ``"module:factory"``, help); each factory is imported when its first spec is built,
as the plugins' entry points are, and no controller module imports this one back. The spec
grammar is :mod:`controllers.specs` (:func:`split_label` and :func:`parse_spec` re-exported
here). At import this module lends its :func:`make` to :mod:`controllers.seats`, where a PPO
agent's low-level spec is built.
"""

from __future__ import annotations

import importlib
import re
import types
from dataclasses import dataclass
from importlib.metadata import entry_points

from controllers import seats
from controllers.base import Controller
from controllers.families import BUILTINS, Factory, LazyFactory
from controllers.shielded import Shielded, parse_shield_spec, shield_options
from controllers.specs import parse_spec, split_label

__all__ = [
    "ENTRY_POINT_GROUP", "Entry", "Factory", "available", "load_plugins", "make", "parse_spec",
    "register", "same_controller", "split_label", "split_specs",
]


@dataclass(frozen=True)
class Entry:
    factory: Factory
    help: str


_REGISTRY: dict[str, Entry] = {}
_PLUGINS_LOADED = False


def register(name: str, factory: Factory, help: str = "", *, overwrite: bool = False) -> None:
    """Register ``factory(arg, options) -> Controller`` under ``name``."""
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"controller {name!r} is already registered")
    _REGISTRY[name] = Entry(factory, help)


_OPTION_KEY = re.compile(r"^[a-z_][a-z0-9_]*$")


def _is_labelled_spec(token: str) -> bool:
    """``'Bound=oracle'``: a label (not an option key) naming a registered controller."""
    key, _, value = token.partition("=")
    _ensure_builtins()
    return not _OPTION_KEY.match(key) and value.strip() in _REGISTRY


def split_specs(text: str) -> list[str]:
    """Split a comma-separated list of specs whose options are themselves comma-separated:
    ``'actn:2,mpc-osqp:level=5,horizon=6,rand'`` → ['actn:2', 'mpc-osqp:level=5,horizon=6',
    'rand'] (a ``key=value`` token without ``:`` continues the previous spec's options,
    unless it is a labelled spec of a registered controller: ``Bound=oracle`` with a label
    that is not a lower-case option name such as ``level`` or ``low_level``)."""
    specs: list[str] = []
    for token in (t.strip() for t in text.split(",")):
        if not token:
            continue
        if specs and specs[-1].count("(") > specs[-1].count(")"):
            specs[-1] += "," + token  # inside shield(...): the wrapped spec's own options
            continue
        if (specs and "=" in token and ":" not in token and ":" in specs[-1]
                and not _is_labelled_spec(token)):
            specs[-1] += "," + token
        else:
            specs.append(token)
    return specs


def load_plugins(modules: list[str] | None = None) -> None:
    """Import user modules (and the ``sleepcruise.controllers`` entry points) that register."""
    for mod in modules or []:
        try:
            importlib.import_module(mod)
        except ImportError as err:
            raise ValueError(f"--plugin {mod!r}: cannot import: {err}") from None
    _load_entry_points()


#: installed packages register controllers under this entry-point group (docs/plugins.md)
ENTRY_POINT_GROUP = "sleepcruise.controllers"


def _load_entry_points() -> None:
    """Load every installed ``sleepcruise.controllers`` entry point, once, when the registry
    is first used. An entry point naming a module imports it (its import registers); one
    naming a callable registers it as the factory under the entry point's name. A plugin that
    fails to load is refused with the entry point's name, value and distribution."""
    global _PLUGINS_LOADED
    if _PLUGINS_LOADED:
        return
    _PLUGINS_LOADED = True  # a plugin that uses the registry while loading does not recurse
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            obj = ep.load()
        except Exception as err:
            _PLUGINS_LOADED = False
            dist = getattr(getattr(ep, "dist", None), "name", None) or "unknown distribution"
            raise ValueError(
                f"controller plugin entry point {ep.name!r} = {ep.value!r} (group "
                f"{ENTRY_POINT_GROUP!r}, from {dist}) failed to load: "
                f"{type(err).__name__}: {err}"
            ) from err
        if callable(obj) and not isinstance(obj, types.ModuleType) and ep.name not in _REGISTRY:
            doc = (getattr(obj, "__doc__", None) or "").strip().splitlines()
            register(ep.name, obj, doc[0] if doc else f"plugin {ep.value}")


def available() -> dict[str, str]:
    _ensure_builtins()
    return {k: v.help for k, v in sorted(_REGISTRY.items())}


def make(spec: str) -> Controller:
    """The controller a spec names; unknown names and bad options are refused clearly."""
    _ensure_builtins()
    label, spec = split_label(spec)
    wrapped = parse_shield_spec(spec)
    if wrapped is not None:  # shield(INNER)[:options]: INNER behind the comfort shield
        inner, shield_opts = wrapped
        ctrl = Shielded(make(inner), shield_options(shield_opts, spec))
        ctrl.spec = spec
        ctrl.label = label
        return ctrl
    name, arg, opts = parse_spec(spec)
    if name not in _REGISTRY:
        lines = "\n  ".join(f"{k}: {v}" for k, v in available().items())
        raise ValueError(f"controller {name!r} (spec {spec!r}) is unknown; available:\n  {lines}")
    ctrl = _REGISTRY[name].factory(arg, opts)
    ctrl.spec = spec
    ctrl.label = label
    return ctrl


def same_controller(a: str, b: str) -> bool:
    """Whether two (possibly labelled) specs build the same controller: the same name,
    argument and options in any order, or controllers of one class with equal
    :meth:`~controllers.base.Controller.driving_config` (``mpc-casadi:level=5`` and the same
    with level 5's weights spelled out). Anything else counts as different (conservative: a
    False only costs driving it again)."""
    sa, sb = split_label(a)[1], split_label(b)[1]
    pa, pb = parse_spec(sa), parse_spec(sb)
    if (pa[0], pa[1], sorted(pa[2].items())) == (pb[0], pb[1], sorted(pb[2].items())):
        return True
    if pa[0] != pb[0]:
        return False
    ca, cb = make(sa), make(sb)
    if type(ca) is not type(cb):
        return False
    config = ca.driving_config()
    return config is not None and config == cb.driving_config()


_BUILTINS_DONE = False


def _ensure_builtins() -> None:
    """Register every family of :data:`controllers.families.BUILTINS` (its factory imported
    on first use), once, then the entry-point plugins."""
    global _BUILTINS_DONE
    if _BUILTINS_DONE:
        _load_entry_points()
        return
    _BUILTINS_DONE = True
    for family in BUILTINS:
        register(family.name, LazyFactory(family.entry_point), family.help, overwrite=True)
    _load_entry_points()


seats.attach(make, lambda: list(available()))
