"""Sleep models: when does the infant wake? (paper §V-A; docs/model.md#sleep-and-wake).

A sleep model reads the wrist-acceleration magnitude of one section, sample by sample at the
IMU rate, and says whether (and at which sample) the infant woke. It keeps whatever memory it
needs across sections. Add a model by subclassing :class:`SleepModel` and calling
:func:`register_sleep_model`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

import numpy as np
from scipy.ndimage import maximum_filter1d

from envs.config import SleepConfig


class SleepModel(ABC):
    """Interface: feed sections of |α_wrist| (m/s²), learn when the infant wakes."""

    @abstractmethod
    def reset(self) -> None:
        """Start of a trip: asleep, no memory."""

    @abstractmethod
    def update(self, wrist_mps2: np.ndarray, dt_s: float) -> int:
        """Consume one section's samples; return the index of the waking sample or −1."""


class WindowMaxSleepModel(SleepModel):
    """The paper's model: awake when max |α_wrist| over the last window (3 s = 300 samples at
    100 Hz) exceeds the threshold (2 m/s²).

    The window's maximum first exceeds the threshold at the very sample that exceeds it (the
    window only delays forgetting, never detecting), so the wake-up sample is the first sample
    above the threshold. :meth:`window_max` gives the monitored signal itself, for plots.
    """

    def __init__(self, threshold_mps2: float, window_s: float) -> None:
        self.threshold_mps2 = float(threshold_mps2)
        self.window_s = float(window_s)

    def reset(self) -> None:
        return None

    def update(self, wrist_mps2: np.ndarray, dt_s: float) -> int:
        above = np.flatnonzero(np.asarray(wrist_mps2) > self.threshold_mps2)
        return int(above[0]) if above.size else -1

    def window_max(self, wrist_mps2: np.ndarray, dt_s: float) -> np.ndarray:
        """Trailing-window maximum of a whole trip's |α_wrist| (m/s²)."""
        n_win = max(int(round(self.window_s / dt_s)), 1)
        x = np.asarray(wrist_mps2, dtype=float)
        return maximum_filter1d(x, size=n_win, origin=(n_win - 1) // 2, mode="nearest")


_REGISTRY: dict[str, Callable[[SleepConfig], SleepModel]] = {
    "paper": lambda cfg: WindowMaxSleepModel(cfg.threshold_mps2, cfg.window_s),
}


def register_sleep_model(name: str, factory: Callable[[SleepConfig], SleepModel]) -> None:
    """Make a sleep model available as ``sleep.model = name``."""
    _REGISTRY[name] = factory


def make_sleep_model(cfg: SleepConfig) -> SleepModel:
    try:
        return _REGISTRY[cfg.model](cfg)
    except KeyError:
        raise ValueError(
            f"sleep.model = {cfg.model!r}: unknown; available: {sorted(_REGISTRY)}"
        ) from None
