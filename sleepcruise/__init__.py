"""sleepcruise: one import for user code (a facade over the project's packages).

Importing it registers the gymnasium env ``SleepCruise-v0``, so after ``import sleepcruise``
``gymnasium.make("SleepCruise-v0")`` works; without any import, name the module in the id as
gymnasium allows: ``gymnasium.make("sleepcruise:SleepCruise-v0")``.

    import sleepcruise as sc
    env = sc.make(config={"traffic": {"setting_index": 3}}, render_mode="rgb_array")
    ctrl = sc.make_controller("actn:5")
    episode = sc.run_episode(ctrl, env, seed=7)
    table = sc.run_comparison(["actn:2", "actn:8"], [0], [0, 1], "results/demo")
    print(sc.controller_summary(table))
    sc.check_controller("actn:5")  # the controller contract (sleepcruise.testing)

The names are the project's own (``envs``, ``controllers``, ``analysis``, ``toolkit``): this
package only re-exports them; nothing inside the project imports it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

import envs as _envs  # registers SleepCruise-v0

#: public name → (module, attribute); imported on first use so that ``import sleepcruise``
#: (and ``gymnasium.make("sleepcruise:SleepCruise-v0")``) stays quick
_LAZY = {
    "controller_summary": ("analysis.stats", "controller_summary"),
    "Controller": ("controllers.base", "Controller"),
    "Episode": ("controllers.episode", "Episode"),
    "run_episode": ("controllers.episode", "run_episode"),
    "available_controllers": ("controllers.registry", "available"),
    "load_plugins": ("controllers.registry", "load_plugins"),
    "make_controller": ("controllers.registry", "make"),
    "check_controller": ("sleepcruise.testing", "check_controller"),
    "ControllerCheckError": ("sleepcruise.testing", "ControllerCheckError"),
    "register_controller": ("controllers.registry", "register"),
    "ConfigError": ("envs.config", "ConfigError"),
    "EnvConfig": ("envs.config", "EnvConfig"),
    "make_env_config": ("envs.config", "make_env_config"),
    "SleepCruiseEnv": ("envs.gym.env", "SleepCruiseEnv"),
    "TripRecord": ("envs.gym.record", "TripRecord"),
    "load_results": ("toolkit.runner", "load_results"),
    "run_comparison": ("toolkit.runner", "run_comparison"),
    "run_trip": ("toolkit.runner", "run_trip"),
}

if TYPE_CHECKING:
    from analysis.stats import controller_summary
    from controllers.base import Controller
    from controllers.episode import Episode, run_episode
    from controllers.registry import available as available_controllers
    from controllers.registry import load_plugins
    from controllers.registry import make as make_controller
    from controllers.registry import register as register_controller
    from envs.config import ConfigError, EnvConfig, make_env_config
    from envs.gym.env import SleepCruiseEnv
    from envs.gym.record import TripRecord
    from sleepcruise.testing import ControllerCheckError, check_controller
    from toolkit.runner import load_results, run_comparison, run_trip


def __getattr__(name: str) -> Any:
    try:
        module, attr = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'sleepcruise' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)


ENV_ID = _envs.ENV_ID


def make(config: EnvConfig | dict | None = None, **kwargs: Any) -> Any:
    """``gymnasium.make("SleepCruise-v0", config=config, **kwargs)``: the env with gymnasium's
    standard wrappers (order enforcing, env checker); ``render_mode`` and field overrides go
    in ``kwargs``."""
    import gymnasium

    return gymnasium.make(ENV_ID, config=config, **kwargs)


__all__ = [
    "ENV_ID",
    "ConfigError",
    "Controller",
    "ControllerCheckError",
    "EnvConfig",
    "Episode",
    "SleepCruiseEnv",
    "TripRecord",
    "available_controllers",
    "check_controller",
    "controller_summary",
    "load_plugins",
    "load_results",
    "make",
    "make_controller",
    "make_env_config",
    "register_controller",
    "run_comparison",
    "run_episode",
    "run_trip",
]
