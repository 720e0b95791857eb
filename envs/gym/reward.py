"""Checkpoint reward R(ε), ε = ETA/ATA (paper §III-C, eq. rewards; docs/model.md#reward),
and the two objectives a trip is scored by (docs/model.md#objectives).

R(ε) = 0 for ε ≤ ε_th, 1 for ε ≥ 1, and an exponential rise in between:
R(ε) = (exp(β x) − 1) / (exp(β) − 1) with x = (ε − ε_th)/(1 − ε_th) and rise rate β > 0,
continuous at both breakpoints and increasing.

Objectives (:data:`OBJECTIVES`), over a trip's sections i = 0 … N−1 with checkpoint rewards
r_i and w_i = 1 where the (asleep) infant woke in section i:

* ``paper`` — the paper's episode return: Σ r_i up to and including the first waking section
  (the episode ends there, §III-F). A wake-up costs the rewards of the sections after it, so
  a wake-up in the last section costs nothing.
* ``whole_route`` — Σ_{i<N} r_i − λ Σ_i w_i over the whole route (the infant resettled at
  the next checkpoint after each wake-up): every wake-up costs λ wherever it happens.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np

Objective = Literal["paper", "whole_route"]
#: The objectives a trip is scored by (module docstring).
OBJECTIVES: tuple[str, ...] = ("paper", "whole_route")
#: λ, the whole-route objective's price of one wake-up (reward units, i.e. on-time sections).
#: The paper's implicit price of a wake-up in section k is the rewards of the sections after
#: it; for a 20-section trip earning r̄ ≈ 0.15 a section (a fixed level 4–5, about 3.0 a
#: trip) its mean over a uniformly placed wake-up is r̄ (N − 1) / 2 ≈ 1.4. λ = 1.5 keeps that
#: average price and removes its dependence on the position (docs/model.md#objectives; the
#: verdicts' sensitivity to λ: docs/results.md#the-whole-route-objective).
DEFAULT_WAKE_PENALTY = 1.5


def check_objective(objective: str) -> str:
    """``objective`` if it is one of :data:`OBJECTIVES`; else ValueError naming it."""
    if objective not in OBJECTIVES:
        raise ValueError(f"objective = {objective!r}: allowed {list(OBJECTIVES)}")
    return objective


def step_reward(checkpoint_reward: float, woke: bool, objective: str = "paper",
                wake_penalty: float = DEFAULT_WAKE_PENALTY) -> float:
    """The reward of one section under ``objective``: r_i, minus λ for a wake-up under
    ``whole_route`` (under ``paper`` the wake-up's price is the episode's end)."""
    if check_objective(objective) == "whole_route" and woke:
        return float(checkpoint_reward) - float(wake_penalty)
    return float(checkpoint_reward)


def objective_return(rewards: Sequence[float] | np.ndarray, woke: Sequence[bool] | np.ndarray,
                     objective: str = "paper",
                     wake_penalty: float = DEFAULT_WAKE_PENALTY) -> float:
    """A trip's return under ``objective`` from its sections' checkpoint rewards and wake
    flags (module docstring). ``whole_route`` needs the whole route driven (the caller
    checks); ``paper`` stops at the first waking section."""
    r = np.asarray(rewards, dtype=float)
    w = np.asarray(woke, dtype=bool)
    if r.shape != w.shape:
        raise ValueError(f"rewards {r.shape} and woke {w.shape} differ in length")
    if check_objective(objective) == "paper":
        end = int(np.argmax(w)) + 1 if w.any() else len(w)
        return float(np.sum(r[:end]))
    return float(np.sum(r) - wake_penalty * np.count_nonzero(w))


def reward(eps: float | np.ndarray, eps_threshold: float, rise_rate: float) -> np.ndarray | float:
    """R(ε) for scalar or array ε (dimensionless)."""
    e = np.asarray(eps, dtype=float)
    x = np.clip((e - eps_threshold) / (1.0 - eps_threshold), 0.0, 1.0)
    r = np.expm1(rise_rate * x) / np.expm1(rise_rate)
    return float(r) if np.ndim(r) == 0 else r


def eps_ratio(eta_s: float, ata_s: float) -> float:
    """ε = ETA / ATA (times from trip start); ATA ≤ 0 cannot happen after a driven section."""
    return float(eta_s / ata_s) if ata_s > 0 else 1.0


def late_rate(eta_s: float, ata_s: float) -> float:
    """The paper's late rate ``max((ATA − ETA) / ETA, 0)`` (ratio; times in s from trip start).

    The single definition: the env's ``info``, the trip metrics and the CLI all use it.
    """
    if not eta_s > 0:
        raise ValueError(f"ETA must be positive, got {eta_s}")
    return max((ata_s - eta_s) / eta_s, 0.0)
