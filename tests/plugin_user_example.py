"""A user's test file for their own controller, using sleepcruise's pytest fixtures.

Not collected with the project's tests (its name does not start with ``test_``):
tests/test_pytest_plugin.py copies it into a fresh folder as ``test_user_controller.py`` and
runs pytest on it in a subprocess, as a user would.
"""

from __future__ import annotations

from typing import Any

import numpy as np

import sleepcruise
from sleepcruise.testing import check_controller


class Gentle(sleepcruise.Controller):
    """A user's controller: slower while the recent peak wrist movement is high."""

    def __init__(self, calm_level: float = 6.0) -> None:
        self.calm_level = calm_level

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        peak_mps2 = float(observation[-1, 0])  # m_max_mps2 of the last section
        return float(np.clip(self.calm_level - 2.0 * peak_mps2, 0.0, 10.0))


def make_gentle(arg: str | None, options: dict[str, str]) -> Gentle:
    return Gentle(float(arg) if arg is not None else 6.0)


sleepcruise.register_controller("gentle", make_gentle, "a user's controller", overwrite=True)


def test_gentle_keeps_the_controller_contract() -> None:
    report = check_controller("gentle:7", setting=3, seed=0)
    assert report.sections >= 1 and all(0.0 <= x <= 7.0 for x in report.levels)


def test_gentle_class_keeps_the_contract_through_the_fixture(sleepcruise_check) -> None:
    sleepcruise_check(Gentle, seed=1)


def test_gentle_drives_a_short_trip(sleepcruise_trip) -> None:
    episode = sleepcruise_trip("gentle:7", setting=3, seed=0)
    levels = episode.record.sections["level"]
    assert 1 <= episode.sections <= 3 and episode.sections == len(levels)
    assert levels.iloc[0] == 7.0  # the first observation is all zeros: the calm level
    assert levels.between(0.0, 7.0).all()
    again = sleepcruise_trip(Gentle(7.0), setting=3, seed=0)
    assert list(again.record.sections["level"]) == list(levels)
