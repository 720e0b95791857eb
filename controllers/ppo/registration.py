"""Registry entries ``ppo-lstm:PATH``, ``ppo-transformer:PATH``, ``ppo-mlp:PATH``.

``PATH`` is a model folder (or run folder, or the zip), or the name of an agent shipped with
the package (``ppo-lstm:paper`` → :func:`controllers.ppo.shipped.shipped_agent`). A bare
name that is both a shipped agent and an existing path (a folder ``./gen`` beside the shipped
``gen``) is refused naming both: ``ppo-lstm:./gen`` (or an absolute path) means the path.
The longitudinal seat is the one the agent was
trained over (``model.json``'s ``low_level``); the options form states it explicitly and is
refused if it differs::

    ppo-lstm:path=runs/lstm,low_level=mpc-osqp
    ppo-lstm:path=runs/lstm,low_level=mpc-osqp,horizon=6     (options after low_level are the MPC's)
    ppo-lstm:path=runs/lstm,low_level=autopilot

:func:`make_lstm`, :func:`make_transformer` and :func:`make_mlp` are the factories of the
rows ``ppo-*`` of :data:`controllers.families.BUILTINS` (which holds their help lines);
torch is imported only when a model is loaded.
"""

from __future__ import annotations

from pathlib import Path

from controllers.base import Controller
from controllers.families import Factory


def resolve_agent_path(policy: str, name: str) -> Path:
    """The folder ``name`` names: an existing path, or a shipped agent of ``policy``.

    Raises FileNotFoundError naming ``name`` and listing the shipped agents of ``policy``;
    ValueError naming both meanings when ``name`` is a shipped agent and an existing path.
    """
    from controllers.ppo.shipped import shipped_agent, shipped_names

    path = Path(name).expanduser()
    found = shipped_agent(policy, name)
    if found is not None and path.exists():
        raise ValueError(
            f"ppo-{policy}:{name} is ambiguous: the shipped {policy} agent {name!r} ({found}) "
            f"or the path {str(path.resolve())!r}; write ppo-{policy}:./{name} for the path, "
            f"or ppo-{policy}:{found} for the shipped agent")
    if path.exists():
        return path
    if found is not None:
        return found
    names = shipped_names(policy)
    raise FileNotFoundError(
        f"ppo-{policy}:{name}: no PPO model at {name!r}: it is neither a model folder nor a "
        f"shipped {policy} agent; "
        f"shipped {policy} agents: {', '.join(names) if names else 'none'} "
        f"(train one with `sleepcruise train --policy {policy} --out PATH`)")


def _factory(policy: str) -> Factory:
    def make(arg: str | None, opts: dict[str, str]) -> Controller:
        from controllers.ppo.agent import SAVED, load_agent
        from controllers.ppo.low_level import spec_from_options

        low_level = spec_from_options(opts) if "low_level" in opts else SAVED
        path = arg if arg is not None else opts.pop("path", None)
        if path is None or opts:
            raise ValueError(f"ppo-{policy} needs a model folder: ppo-{policy}:PATH or "
                             f"ppo-{policy}:path=PATH,low_level=SPEC (PATH written by "
                             f"`sleepcruise train --policy {policy} --out PATH`, or a shipped "
                             "agent's name)"
                             + (f"; unknown options {sorted(opts)} (allowed: path, low_level "
                                "followed by the low level's own options)" if opts else ""))
        return load_agent(resolve_agent_path(policy, path), policy=policy, low_level=low_level)

    return make


#: the factories of ``ppo-lstm:…``, ``ppo-transformer:…``, ``ppo-mlp:…``
make_lstm = _factory("lstm")
make_transformer = _factory("transformer")
make_mlp = _factory("mlp")
