"""Equal-budget hyper-parameter tuning on Optuna (``sleepcruise tune``, docs/tuning.md).

A module per idea: :mod:`~toolkit.tuning.space` (typed search spaces),
:mod:`~toolkit.tuning.families` (what a family is), :mod:`~toolkit.tuning.registry`
(the families by name), :mod:`~toolkit.tuning.ppo`,
:mod:`~toolkit.tuning.mpc`, :mod:`~toolkit.tuning.fixed` (the built-in families),
:mod:`~toolkit.tuning.trips` (the validation trips and the one function that drives them),
:mod:`~toolkit.tuning.budget` (CPU time), :mod:`~toolkit.tuning.storage` (shared storage and
dead trials), :mod:`~toolkit.tuning.study` (the study loop), :mod:`~toolkit.tuning.outputs`
(table, plots, best trial), :mod:`~toolkit.tuning.final` (the winner once more).
"""

from __future__ import annotations

from toolkit.tuning.families import Family, TrialContext
from toolkit.tuning.final import run_final
from toolkit.tuning.registry import family_names, get_family, register_family
from toolkit.tuning.space import Choice, Fixed, Float, Int, Space, SpaceError
from toolkit.tuning.study import Tuned, tune

__all__ = ["Choice", "Family", "Fixed", "Float", "Int", "Space", "SpaceError", "TrialContext",
           "Tuned", "family_names", "get_family", "register_family", "run_final", "tune"]
