"""Checkpoint reward R(ε), ε = ETA/ATA (paper §III-C, eq. rewards; docs/model.md#reward).

R(ε) = 0 for ε ≤ ε_th, 1 for ε ≥ 1, and an exponential rise in between:
R(ε) = (exp(β x) − 1) / (exp(β) − 1) with x = (ε − ε_th)/(1 − ε_th) and rise rate β > 0,
continuous at both breakpoints and increasing.
"""

from __future__ import annotations

import numpy as np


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
