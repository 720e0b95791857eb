"""The pytest plugin of sleepcruise: fixtures that drive a controller on a short trip.

Installed with the package (entry point ``sleepcruise.pytest_plugin`` in the ``pytest11``
group), so any test in an environment with sleepcruise gets the fixtures; without the entry
point load it with ``pytest -p sleepcruise.pytest_plugin`` (harmless when it is installed
too: the entry point has the module's name, so pytest registers it once). Disable it with
``-p no:sleepcruise.pytest_plugin``.

Fixtures:

* ``sleepcruise_trip`` — a factory ``(controller, setting=3, seed=0, config=None,
  max_sections=None) -> Episode`` that drives ``controller`` (a spec, a controller or a
  zero-argument factory) on a short trip (:data:`sleepcruise.testing.SHORT_TRIP`, with
  ``config`` merged over it) of traffic setting ``setting``;
* ``sleepcruise_check`` — :func:`sleepcruise.testing.check_controller`.

A user's test file::

    def test_my_controller_drives_a_short_trip(sleepcruise_trip):
        episode = sleepcruise_trip("mine:gain=2", setting=3, seed=0)
        assert episode.sections == 3
        assert episode.record.sections["level"].between(0, 10).all()

    def test_my_controller_keeps_the_contract(sleepcruise_check):
        sleepcruise_check("mine:gain=2")
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from controllers.episode import Episode
    from envs.config import EnvConfig
    from sleepcruise.testing import CheckReport, ControllerSource

TripFactory = Callable[..., "Episode"]


@pytest.fixture
def sleepcruise_trip() -> Iterator[TripFactory]:
    """A factory that drives a controller on a short trip and returns its
    :class:`controllers.episode.Episode`; the envs it made are closed after the test."""
    envs: list[Any] = []

    def drive(
        controller: ControllerSource,
        setting: int | None = 3,
        seed: int = 0,
        config: EnvConfig | dict | None = None,
        max_sections: int | None = None,
    ) -> Episode:
        import gymnasium

        import envs as envs_pkg
        from controllers.episode import run_episode
        from sleepcruise.testing import build_controller, env_config

        ctrl = build_controller(controller)
        env = gymnasium.make(envs_pkg.ENV_ID, config=env_config(config, setting))
        envs.append(env)
        return run_episode(ctrl, env, seed=seed, max_sections=max_sections)

    yield drive
    for env in envs:
        env.close()


@pytest.fixture
def sleepcruise_check() -> Callable[..., CheckReport]:
    """:func:`sleepcruise.testing.check_controller` (same arguments)."""
    from sleepcruise.testing import check_controller

    return check_controller
