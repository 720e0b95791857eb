"""Build controllers from short spec strings: ``actn:8``, ``rand``, ``mpc-osqp:level=5``, ….

A spec is ``NAME`` or ``NAME:ARG`` or ``NAME:key=value,key=value``, optionally labelled
``LABEL=SPEC`` (``LSTM=ppo-lstm:runs/lstm``): the label names the controller in tables and
figures. Users register their own
controllers from their own module (``register("mine", factory)``) and load that module with
the CLI's ``--plugin MODULE`` or the entry-point group ``sleepcruise.controllers``.
"""

from __future__ import annotations

import importlib
import re
import types
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points

from controllers.base import Controller

Factory = Callable[[str | None, dict[str, str]], Controller]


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


_LABEL = re.compile(r"^([A-Za-z][\w.+-]*)=(.+)$")


def split_label(spec: str) -> tuple[str, str]:
    """``'LSTM=ppo-lstm:DIR'`` → ('LSTM', 'ppo-lstm:DIR'); an unlabelled spec is its own label."""
    spec = spec.strip()
    m = _LABEL.match(spec)
    if m and ":" not in m.group(1):
        return m.group(1), m.group(2)
    return spec, spec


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
        if (specs and "=" in token and ":" not in token and ":" in specs[-1]
                and not _is_labelled_spec(token)):
            specs[-1] += "," + token
        else:
            specs.append(token)
    return specs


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
    name, arg, opts = parse_spec(spec)
    if name not in _REGISTRY:
        lines = "\n  ".join(f"{k}: {v}" for k, v in available().items())
        raise ValueError(f"controller {name!r} (spec {spec!r}) is unknown; available:\n  {lines}")
    ctrl = _REGISTRY[name].factory(arg, opts)
    ctrl.spec = spec
    ctrl.label = label
    return ctrl


def _float(value: str, what: str, lo: float, hi: float) -> float:
    try:
        x = float(value)
    except ValueError:
        raise ValueError(f"{what} = {value!r}: must be a number in [{lo}, {hi}]") from None
    if not lo <= x <= hi:
        raise ValueError(f"{what} = {x}: allowed [{lo}, {hi}]")
    return x


def _actn(arg: str | None, opts: dict[str, str]) -> Controller:
    from controllers.baselines import FixedLevel

    if arg is None and set(opts) - {"level"}:
        raise ValueError(f"actn: unknown options {sorted(set(opts) - {'level'})}; use actn:LEVEL")
    value = arg if arg is not None else opts.get("level")
    if value is None:
        raise ValueError("actn needs a level: actn:8 (any level 0..10)")
    return FixedLevel(_float(value, "actn level", 0.0, 10.0))


def _rand(arg: str | None, opts: dict[str, str]) -> Controller:
    from controllers.baselines import RandomLevel

    bad = set(opts) - {"discrete"}
    if arg is not None or bad:
        raise ValueError(
            f"rand: unknown options {sorted(bad) or arg!r}; allowed: discrete=true|false"
        )
    discrete = opts.get("discrete", "true").lower()
    if discrete not in ("true", "false"):
        raise ValueError(f"rand discrete = {discrete!r}: allowed true|false")
    return RandomLevel(discrete=discrete == "true")


_BUILTINS_DONE = False


def _ensure_builtins() -> None:
    global _BUILTINS_DONE
    if _BUILTINS_DONE:
        _load_entry_points()
        return
    _BUILTINS_DONE = True
    register(
        "actn",
        _actn,
        "fixed level at every checkpoint: actn:8 (paper Actn8), actn:2, …",
        overwrite=True,
    )
    register(
        "rand",
        _rand,
        "uniform random level each checkpoint (paper Rand); rand:discrete=false for [0,10]",
        overwrite=True,
    )
    from controllers.oracle import make_oracle

    register(
        "oracle",
        make_oracle,
        "CLAIRVOYANT bound (sees the trip's future; not a real controller): best level "
        "sequence by beam search, oracle:beam=16,levels=11,objective=reward|late",
        overwrite=True,
    )
    for module in ("controllers.mpc.registration", "controllers.ppo.registration"):
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as err:
            if err.name != module:  # a real missing dependency must not pass silently
                raise
    _load_entry_points()
