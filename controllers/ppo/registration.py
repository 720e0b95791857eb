"""Registry entries ``ppo-lstm:PATH``, ``ppo-transformer:PATH``, ``ppo-mlp:PATH``.

Imported by :mod:`controllers.registry`; torch is imported only when a model is loaded.
"""

from __future__ import annotations

from controllers.base import Controller
from controllers.registry import register


def _factory(policy: str):
    def make(arg: str | None, opts: dict[str, str]) -> Controller:
        from controllers.ppo.agent import load_agent

        path = arg if arg is not None else opts.pop("path", None)
        if path is None or opts:
            raise ValueError(f"ppo-{policy} needs a model folder: ppo-{policy}:PATH "
                             f"(written by `sleepcruise train --policy {policy} --out PATH`)"
                             + (f"; unknown options {sorted(opts)}" if opts else ""))
        return load_agent(path, policy=policy)

    return make


for _policy in ("lstm", "transformer", "mlp"):
    register(f"ppo-{_policy}", _factory(_policy),
             f"trained PPO agent with the {_policy} network: ppo-{_policy}:MODEL_DIR",
             overwrite=True)
