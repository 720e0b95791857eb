"""sleepcruise.testing.check_controller: every built-in controller keeps the contract, and each
way of breaking it is refused by its own check with a message naming controller and value."""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import sleepcruise
from controllers import registry
from controllers.base import Controller
from sleepcruise.testing import (
    CHECKS,
    SHORT_TRIP,
    CheckReport,
    ControllerCheckError,
    check_controller,
    env_config,
)

AGENTS = Path(__file__).resolve().parents[1] / "controllers" / "ppo" / "agents"
#: the MPCs plan every 0.1 s: two sections keep their checks to a few seconds
TWO_SECTIONS = {"route": {"length_m": 400.0}}


@pytest.mark.parametrize(
    ("spec", "config"),
    [
        ("actn:0", None),
        ("actn:5", None),
        ("actn:10", None),
        ("rand", None),
        ("rand:discrete=false", None),
        ("oracle:beam=2,levels=3", None),
        ("mpc-osqp:level=5", TWO_SECTIONS),
        ("mpc-casadi:level=5", TWO_SECTIONS),
        ("ppo-lstm:paper", None),
        ("ppo-transformer:paper", None),
        ("ppo-lstm:gen", None),
        ("ppo-transformer:gen", None),
    ],
)
def test_every_builtin_controller_passes(spec: str, config: dict | None) -> None:
    report = check_controller(spec, setting=3, seed=0, config=config)
    assert isinstance(report, CheckReport) and report.checks == CHECKS
    assert spec in report.controller
    n_route = 2 if config else 3
    assert 1 <= report.sections <= n_route and len(report.levels) == report.sections
    assert report.terminated or report.sections == n_route  # a wake-up or the route's end
    assert all(0.0 <= x <= 10.0 for x in report.levels)


def test_an_agent_over_the_mpc_seat_passes(tmp_path: Path) -> None:
    """``ppo-lstm:path=DIR,low_level=mpc-osqp``: the paper agent's network seated over OSQP
    (model.json's ``low_level``; no shipped agent is trained over an MPC). The outcome
    compared between drives includes what the MPC drove, not only the levels."""
    model = tmp_path / "model"
    shutil.copytree(AGENTS / "lstm-paper" / "model", model)
    meta = json.loads((model / "model.json").read_text())
    meta["low_level"] = "mpc-osqp"
    meta["train_config"]["low_level"] = "mpc-osqp"
    (model / "model.json").write_text(json.dumps(meta))
    spec = f"ppo-lstm:path={model},low_level=mpc-osqp"
    assert registry.make(spec).low_level() is not None
    report = check_controller(spec, config=TWO_SECTIONS)
    assert report.checks == CHECKS and report.sections == 2


def test_the_facade_exports_it() -> None:
    assert sleepcruise.check_controller is check_controller
    assert sleepcruise.ControllerCheckError is ControllerCheckError
    assert issubclass(ControllerCheckError, AssertionError)
    assert "check_controller" in dir(sleepcruise)


def test_the_module_docstring_example_runs_as_pasted() -> None:
    import textwrap

    import sleepcruise.testing

    doc = sleepcruise.testing.__doc__
    block = doc.split("::\n", 1)[1].split("\nEvery check drives", 1)[0]
    code = textwrap.dedent(block)
    assert "def test_gentle_keeps_the_controller_contract" in code
    namespace: dict[str, Any] = {}
    exec(compile(code, "sleepcruise.testing docstring", "exec"), namespace)
    namespace["test_gentle_keeps_the_controller_contract"]()


def test_bad_arguments_of_the_check_are_not_blamed_on_the_controller() -> None:
    for kwargs, words in (({"seed": -1}, "seed = -1"), ({"observations": 2.5}, "observations"),
                          ({"max_sections": 0}, "max_sections = 0")):
        with pytest.raises(ValueError, match=words) as caught:
            check_controller("actn:5", **kwargs)
        assert not isinstance(caught.value, ControllerCheckError)
    with pytest.raises(sleepcruise.ConfigError, match="route.length_m"):
        check_controller("actn:5", config={"route": {"length_m": 1.0}})


def test_the_config_override_is_merged_over_the_short_trip() -> None:
    cfg = env_config({"route": {"checkpoint_spacing_m": 300.0}}, setting=5)
    assert cfg.route.length_m == SHORT_TRIP["route"]["length_m"]
    assert cfg.route.checkpoint_spacing_m == 300.0 and cfg.traffic.setting_index == 5
    report = check_controller("actn:0", config={"route": {"checkpoint_spacing_m": 300.0}})
    assert report.sections == 2


# --------------------------------------------------------------------- broken controllers
class Level(Controller):
    """A fixed level; the broken controllers below change one thing each."""

    level: Any = 4.0

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        return self.level


class NotAController:
    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        return 4.0


class NoInfo(Controller):
    def act(self, observation: np.ndarray) -> float:  # type: ignore[override]
        return 4.0


class BadSeat(Level):
    def low_level(self) -> Any:
        return "mpc-osqp"


class ReturnsNaN(Level):
    level = float("nan")


class ReturnsEleven(Level):
    level = 11


class ReturnsText(Level):
    level = "5"


class ReturnsArray(Level):
    level = np.array([5.0])


class FromObservation(Controller):
    """Reads the level off the observation: fine on the real ones, out of range for others."""

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        return float(observation.sum())


class Scribbles(Level):
    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        observation[-1, 0] = 1.0
        return 4.0


class FailsInTrip(Controller):
    """Chokes on the info of a driven section (the reset info passes)."""

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        if "eps" in info:
            raise RuntimeError("lost the plot")
        return 4.0


class Unseeded(Controller):
    """Random levels from a generator seeded once, at construction, from the OS."""

    def __init__(self) -> None:
        self.rng = np.random.default_rng()

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        return float(self.rng.uniform(0.0, 10.0))


class NeverResets(Controller):
    """Counts the sections it has driven, across trips."""

    def __init__(self) -> None:
        self.n = 0

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        self.n += 1
        return float(self.n % 11)


class HoldsALock(Level):
    def __init__(self) -> None:
        self.lock = threading.Lock()


class DropsItsSolver(Controller):
    """Leaves its solver out of copies (as one does with an unpicklable handle) and never
    rebuilds it: the copy cannot drive."""

    def __init__(self) -> None:
        self.solver = lambda observation: 4.0

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k != "solver"}

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        return self.solver(observation)


@pytest.mark.parametrize(
    ("source", "check", "words"),
    [
        (NotAController(), "interface", "not a controllers.base.Controller"),
        ("no-such-controller:5", "interface", "the registry does not build spec"),
        ("actn:12", "interface", "allowed [0.0, 10.0]"),
        (NoInfo(), "interface", "cannot be called as act(observation, info)"),
        (BadSeat(), "interface", "low_level() returned 'mpc-osqp' (str)"),
        (ReturnsNaN(), "levels", "act() returned level nan"),
        (ReturnsEleven(), "levels", "act() returned level 11.0"),
        (ReturnsText(), "levels", "act() returned '5' (str)"),
        (ReturnsArray(), "levels", "act() returned array([5.]) (ndarray)"),
        (FromObservation, "levels", "drawn from Box(0.0, inf, (5, 14), float32)"),
        (Scribbles(), "levels", "modified its observation in place"),
        (FailsInTrip(), "trip",
         "act() raised RuntimeError: lost the plot (at section 1 of trip A (seed 0))"),
        (Unseeded, "determinism", "a second fresh instance driving trip A (seed 0): levels"),
        (Unseeded(), "determinism", "the same controller reset with the same seed"),
        (NeverResets, "reset", "trip A (seed 0) driven again after trip B (seed 1)"),
        (HoldsALock(), "deepcopy", "copy.deepcopy of the controller before its first trip "
                                   "raised TypeError"),
        (DropsItsSolver(), "deepcopy", "act() raised AttributeError: 'DropsItsSolver' object "
                                       "has no attribute 'solver' (at section 0 of a "
                                       "copy.deepcopy taken before its first trip"),
    ],
    ids=lambda x: x if isinstance(x, str) else getattr(x, "__name__", type(x).__name__),
)
def test_each_broken_rule_is_refused_by_its_check(source: Any, check: str, words: str) -> None:
    with pytest.raises(ControllerCheckError) as caught:
        check_controller(source, observations=8)
    err = caught.value
    assert err.check == check, str(err)
    assert words in str(err), str(err)
    assert str(err).startswith(f"check_controller [{check}] failed for ")
    name = source if isinstance(source, str) else getattr(source, "__name__",
                                                             type(source).__name__)
    assert name in err.controller


def test_the_outcome_is_compared_not_only_the_levels() -> None:
    """A low-level seat whose driving depends on the trips before fails although every level
    is the same (fresh instances agree; reuse after trip B does not)."""
    from envs.vehicle.longitudinal import LongitudinalController

    class Drifting:
        period_s = 0.1
        compiled = False

        def __init__(self) -> None:
            self.trips = 0

        def reset(self, *, seed: int | None = None) -> None:
            self.trips += 1

        def command(self, ctx: Any) -> float:
            return 0.5 + 0.1 * self.trips

    assert isinstance(Drifting(), LongitudinalController)

    class Seated(Level):
        def __init__(self) -> None:
            self.seat = Drifting()

        def low_level(self) -> Any:
            return self.seat

    with pytest.raises(ControllerCheckError) as caught:
        check_controller(Seated, config=TWO_SECTIONS)
    err = caught.value
    assert err.check == "reset", str(err)
    assert "trip A (seed 0) driven again after trip B (seed 1)" in str(err)
    assert "the same levels drove a different trip" in str(err)
    assert "section 0 ata_s " in str(err) and "np.float64" not in str(err)
