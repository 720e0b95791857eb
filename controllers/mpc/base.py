"""The base class of both MPCs: options, the step problem, warm-start bookkeeping, fallbacks.

A subclass names its options model (:attr:`MpcBase.options_model`, a
:class:`controllers.mpc.options.MpcOptions`) and implements :meth:`MpcBase._prepare` and
:meth:`MpcBase._solve`, which returns a :class:`Plan` or ``None``.
:meth:`MpcBase.command` never raises for an infeasible or failed solve: it first checks the
stop line exactly (:attr:`controllers.mpc.problem.StepProblem.feasible`), and when the step is
infeasible or the solve fails it shifts the last plan (if that plan still keeps the current
stop bound from the current state) or else applies
:func:`controllers.mpc.problem.safe_braking_command`. It counts ``fallbacks`` (with
``fallback_reasons``) and records ``solve_times_s`` (the solver call alone),
``command_times_s`` (all of ``command``), ``iterations`` and ``statuses``. A car pinned at
standstill before a stop bound (:attr:`controllers.mpc.problem.StepProblem.pinned`) is held
with the braking law without a solve (``holds``; not a fallback). Fallbacks are counted by
category (``fallbacks_by_category``: infeasible, iteration_limit, time_limit, numerical), and
after ``max_consecutive_fallbacks`` in a row the MPC raises
:class:`envs.vehicle.longitudinal.ControllerGaveUp`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import Counter
from dataclasses import dataclass
from time import perf_counter
from typing import Any, ClassVar

import numpy as np
from numba import njit

from controllers.mpc.model import LinearModel, S, WristParams, linear_model
from controllers.mpc.options import MpcOptions
from controllers.mpc.problem import StepProblem, build_step_problem, safe_braking_command
from envs.vehicle.longitudinal import ControllerGaveUp, LongitudinalContext

#: brake command (m/s²) that holds a car pinned at standstill (the brakes hold; a stopped car
#: does not reverse)
HOLD_DECEL_MPS2 = 0.5
#: the categories a fallback is counted under (``fallbacks_by_category``)
FALLBACK_CATEGORIES: tuple[str, ...] = ("infeasible", "iteration_limit", "time_limit", "numerical")


def failure_category(reason: str) -> str:
    """The category of a failure text ``"<category>: <detail>"`` (see :class:`MpcBase`);
    a text that does not start with a known category counts as ``numerical``."""
    head = reason.split(":", 1)[0].strip()
    return head if head in FALLBACK_CATEGORIES else "numerical"


@njit(cache=True)
def _shifted_positions_into(
    x: np.ndarray, i: int, n: int, dt_s: float, offset_m: float, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """The last plan's positions at k = 1..N from now (:meth:`MpcBase.shifted_plan_positions`:
    extrapolated at the plan's end at its end speed, re-based on the plan's own start) plus
    ``offset_m``, into ``out`` (N,)."""
    s_i = x[i, S]
    v_end = x[n, 1]
    for m in range(n):
        k = m + 1 + i
        over = k - n if k > n else 0
        out[m] = ((x[min(k, n), S] + v_end * float(over) * dt_s) - s_i) + offset_m


@njit(cache=True)
def _all_finite(u: np.ndarray) -> bool:  # pragma: no cover - compiled
    """``np.all(np.isfinite(u))`` for a 1-D array, compiled (a loop: numba has no
    generator ``all``)."""
    for k in range(u.shape[0]):  # noqa: SIM110
        if not np.isfinite(u[k]):
            return False
    return True


_BASE_WARM = [False]


def warm_up_base_kernels() -> None:
    """Load (or compile) this module's kernels once per process, outside any timed decision
    (called when the first MPC is made)."""
    if _BASE_WARM[0]:
        return
    x = np.zeros((3, 5))
    _shifted_positions_into(x, 0, 2, 0.1, 0.0, np.zeros(2))
    _all_finite(np.zeros(2))
    _BASE_WARM[0] = True


@dataclass
class Plan:
    """A solved plan: commands u_0..u_{N−1} (m/s²), states x_0..x_N (relative s)."""

    time_s: float
    position_m: float
    u_mps2: np.ndarray
    x: np.ndarray
    iterations: int
    status: str


class MpcBase(ABC):
    """Shared machinery of :class:`OsqpMPC` and :class:`CasadiMPC` (see module docstring).

    Failure protocol: a subclass's :meth:`_solve` that fails returns ``None`` and sets
    ``self._last_failure = "<category>: <detail>"``, the category one of
    :data:`FALLBACK_CATEGORIES`; fallbacks are counted per category
    (``fallbacks_by_category``) and per full text (``fallback_reasons``).

    Snapshots: pickling or deep-copying an MPC drops the attributes named in
    :attr:`_unpicklable_attrs` (built solvers; they are set to ``None`` on restore, and the
    subclass rebuilds them on the next solve when its solver attribute is ``None``). A copy
    must continue exactly as the original would: a solver whose state is not a function of
    the object's arrays is rebuilt to that state (``mpc-osqp`` replays a log of its calls).
    """

    compiled = False
    #: attributes that cannot be pickled (built solver objects): dropped by ``__getstate__``,
    #: set to ``None`` by ``__setstate__``; subclasses extend this tuple
    _unpicklable_attrs: ClassVar[tuple[str, ...]] = ()
    #: registry name
    name: ClassVar[str] = ""
    #: the options this MPC takes (shared ones plus the solver's own)
    options_model: ClassVar[type[MpcOptions]] = MpcOptions

    def __init__(self, options: MpcOptions | None = None, **kwargs: Any) -> None:
        """``options`` (validated already) or keyword options (validated here)."""
        if options is None:
            options = self.options_model.from_kwargs(**kwargs)
        elif kwargs or not isinstance(options, self.options_model):
            raise ValueError(
                f"{type(self).__name__}: pass a {self.options_model.__name__} or keyword "
                f"options, not both (got {type(options).__name__} and {sorted(kwargs)})"
            )
        self.options = options
        self.period_s = self.options.period_s
        self.horizon_steps = self.options.horizon_steps
        self._model: LinearModel | None = None
        self._model_key_fast: tuple = ()
        warm_up_base_kernels()
        self.reset()

    @property
    def wants_true_state(self) -> bool:
        """True for an oracle MPC: the backend then adds the true wrist state to the context."""
        return bool(self.options.oracle)

    @property
    def label(self) -> str:
        """Registry name, with " (oracle)" when it plans from the true wrist state."""
        return f"{self.name} (oracle)" if self.options.oracle else self.name

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        for name in self._unpicklable_attrs:
            state.pop(name, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        for name in self._unpicklable_attrs:
            setattr(self, name, None)

    # -- bookkeeping -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None) -> None:
        """Start of a trip: forget the plan, the counters and all solver warm-start state
        (:meth:`_reset_solver`), so the same trip comes out the same with a reused object."""
        self._plan: Plan | None = None
        self.fallbacks = 0
        self.holds = 0
        self.consecutive_fallbacks = 0
        self.fallback_reasons: Counter[str] = Counter()
        self.fallbacks_by_category: Counter[str] = Counter({c: 0 for c in FALLBACK_CATEGORIES})
        self.solve_times_s: list[float] = []
        self.command_times_s: list[float] = []
        self.iterations: list[int] = []
        self.statuses: Counter[str] = Counter()
        self.last_problem: StepProblem | None = None
        self._last_failure = ""
        self._reset_warm_start()
        self._reset_solver()

    def _reset_warm_start(self) -> None:
        """Forget solver warm-start data (subclasses)."""

    def _reset_solver(self) -> None:
        """Start of a trip: forget any state a built solver carries between solves
        (subclasses; e.g. drop the solver so the next solve builds it afresh)."""

    def model_for(self, ctx: LongitudinalContext) -> LinearModel:
        """The ZOH model at ``period_s`` for the context's lag and wrist (cached)."""
        fast_key = (
            ctx.actuator_lag_s,
            ctx.wrist_mass_kg,
            ctx.wrist_stiffness_npm,
            ctx.wrist_damping_nspm,
        )
        m = self._model
        if m is not None and fast_key == getattr(self, "_model_key_fast", None):
            return m  # the same context numbers as last time (the common case)
        key = (
            self.period_s,
            float(ctx.actuator_lag_s),
            float(ctx.wrist_mass_kg),
            float(ctx.wrist_stiffness_npm),
            float(ctx.wrist_damping_nspm),
            self.options.wrist_form,
        )
        if m is None or getattr(self, "_model_key", None) != key:
            wrist = WristParams(ctx.wrist_mass_kg, ctx.wrist_stiffness_npm, ctx.wrist_damping_nspm)
            m = linear_model(self.period_s, ctx.actuator_lag_s, wrist, self.options.wrist_form)
            self._model = m
            self._model_key = key
        self._model_key_fast = fast_key
        return m

    def _steps_since_plan(self, time_s: float) -> int:
        assert self._plan is not None
        return int(round((time_s - self._plan.time_s) / self.period_s))

    def shifted_plan_positions(self, time_s: float, position_m: float = 0.0) -> np.ndarray | None:
        """Positions (m) of the last plan at k = 1..N from now (extrapolated at its end), as
        relative motions of that plan (re-based on its own start) plus ``position_m``;
        compiled (:func:`_shifted_positions_into`), a fresh array. None without a usable plan.
        """
        if self._plan is None:
            return None
        i = self._steps_since_plan(time_s)
        n = self.horizon_steps
        if i < 0 or i > n:
            return None
        out = np.empty(n)
        _shifted_positions_into(self._plan.x, i, n, self.period_s, position_m, out)
        return out

    # -- the seat ----------------------------------------------------------------------------
    def command(self, ctx: LongitudinalContext) -> float:
        """Acceleration command (m/s²) for the next ``period_s``; never raises on a bad solve."""
        t0 = perf_counter()
        model = self.model_for(ctx)
        s_lin = self.shifted_plan_positions(ctx.time_s, ctx.position_m)
        problem = build_step_problem(ctx, self.options, model, s_lin)
        self.last_problem = problem
        u: float | None = None
        reason = ""
        if problem.pinned:
            # standstill hold (not a fallback): brake to stay, no solve
            self.holds += 1
            self.statuses["standstill hold"] += 1
            self._reset_warm_start()
            u = min(safe_braking_command(problem, self.options.max_decel_mps2), -HOLD_DECEL_MPS2)
        elif not problem.feasible:
            reason = "infeasible: stop line closer than the braking distance"
        else:
            self._prepare(problem)  # builds the solver once; a failure here is a bug: raise
            t_solve = perf_counter()
            try:
                plan = self._solve(problem)
            except (RuntimeError, ValueError, ArithmeticError) as err:
                plan = None
                self._last_failure = f"numerical: {type(err).__name__}: {err}"[:200]
            self.solve_times_s.append(perf_counter() - t_solve)
            if plan is not None:
                self.iterations.append(plan.iterations)
                self.statuses[plan.status] += 1
                if _all_finite(plan.u_mps2):
                    self._plan = plan
                    self.consecutive_fallbacks = 0
                    u = min(max(float(plan.u_mps2[0]), problem.u_lo), problem.u_hi)
                else:
                    reason = "numerical: non-finite plan"
            else:
                reason = self._last_failure
        if u is None:
            u = self._fallback(problem, reason)
        self.command_times_s.append(perf_counter() - t0)
        limit = self.options.max_consecutive_fallbacks
        if self.consecutive_fallbacks >= limit:
            raise ControllerGaveUp(
                f"{self.label}: {self.consecutive_fallbacks} fallbacks in a row (limit "
                f"max_consecutive_fallbacks = {limit}) at t = {ctx.time_s:.1f} s, last: {reason}"
            )
        return u

    def _fallback(self, problem: StepProblem, reason: str) -> float:
        """Shift the last plan if it still keeps the stop bound; else brake safely."""
        self.fallbacks += 1
        self.consecutive_fallbacks += 1
        self.fallback_reasons[reason] += 1
        self.fallbacks_by_category[failure_category(reason)] += 1
        self._reset_warm_start()
        plan = self._plan
        if plan is not None:
            i = self._steps_since_plan(problem.time_s)
            if 1 <= i < self.horizon_steps:
                rest = plan.u_mps2[i:]
                roll = problem.model.rollout(problem.x0, rest)
                if np.all(roll[1:, S] <= problem.stop_rel + 1e-3):
                    return float(np.clip(rest[0], problem.u_lo, problem.u_hi))
        return safe_braking_command(problem, self.options.max_decel_mps2)

    @abstractmethod
    def _prepare(self, problem: StepProblem) -> None:
        """Build the solver for this problem's model if not built yet (outside the timing)."""

    @abstractmethod
    def _solve(self, problem: StepProblem) -> Plan | None:
        """Solve one step; ``None`` (and ``self._last_failure``) when it fails."""
