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


def vibration_dose_value(accel_mps2: np.ndarray, dt_s: float) -> float:
    """VDV = (∫ a⁴ dt)^{1/4} (m/s^1.75), ISO 2631-1:1997 §6.3 eq. (5), rectangle rule."""
    a = np.asarray(accel_mps2, dtype=float)
    return float(np.sum(a**4) * dt_s) ** 0.25


class VdvSleepModel(SleepModel):
    """Waking by accumulated motion: awake when the vibration dose value of |α_wrist| over the
    last ``window_s`` exceeds ``threshold_mps175`` (m/s^1.75).

    Source: ISO 2631-1:1997 §6.3, the fourth-power vibration dose value
    VDV = (∫ a⁴ dt)^{1/4}, which the standard recommends over the RMS for motion with
    occasional shocks: a dose grows with both amplitude and duration, so a long moderate
    shake can wake the infant when no single sample comes near the paper's 2 m/s² peak, and a
    short loud spike may not. Chosen over a hazard model because it has a standard definition,
    one parameter besides its window and no random draw (a trip stays a function of its seed).

    The window: a trailing ``window_s`` sum of a⁴·dt (shorter at the trip's start), kept
    across sections. **Unweighted**: the ISO weightings (W_k, W_d) describe seated or standing
    adults' whole-body sensitivity, not an infant's wrist, and the wrist acceleration is
    already the output of the wrist's own mass–spring–damper; unweighted keeps the model
    exactly checkable (a sinusoid's VDV has a closed form). Threshold **invented**
    (default 3.5 m/s^1.75, well below ISO 2631-1 Annex B's 8.5 m/s^1.75 health caution level
    for adults): on default 6 km trips the largest 30 s dose is ≈ 2.4 at fixed level 2, ≈ 3.45
    at level 5 and ≈ 4.5 at level 8, so level 5 sits at the border as it does under the
    paper's peak model; vary it with ``sleep.vdv_threshold_mps175``.
    """

    def __init__(self, threshold_mps175: float, window_s: float) -> None:
        self.threshold_mps175 = float(threshold_mps175)
        self.window_s = float(window_s)
        self._tail = np.zeros(0)  # the last (window − 1) samples' a⁴ (m⁴/s⁸)

    def reset(self) -> None:
        self._tail = np.zeros(0)

    def update(self, wrist_mps2: np.ndarray, dt_s: float) -> int:
        n_win = max(int(round(self.window_s / dt_s)), 1)
        a4 = np.asarray(wrist_mps2, dtype=float) ** 4
        if a4.size == 0:
            return -1
        x = np.concatenate([self._tail, a4])
        cs = np.concatenate([[0.0], np.cumsum(x)])
        k = np.arange(len(self._tail), len(x))  # index in x of each new sample
        dose4 = (cs[k + 1] - cs[np.maximum(k + 1 - n_win, 0)]) * dt_s  # ∫ a⁴ dt over window
        self._tail = x[-(n_win - 1) :] if n_win > 1 else np.zeros(0)
        above = np.flatnonzero(dose4 > self.threshold_mps175**4)
        return int(above[0]) if above.size else -1

    def vdv(self, wrist_mps2: np.ndarray, dt_s: float) -> np.ndarray:
        """Trailing-window VDV of a whole trip's |α_wrist| (m/s^1.75), for plots and tests."""
        n_win = max(int(round(self.window_s / dt_s)), 1)
        a4 = np.asarray(wrist_mps2, dtype=float) ** 4
        cs = np.concatenate([[0.0], np.cumsum(a4)])
        k = np.arange(a4.size)
        return (np.maximum(cs[k + 1] - cs[np.maximum(k + 1 - n_win, 0)], 0.0) * dt_s) ** 0.25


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


register_sleep_model(
    "vdv", lambda cfg: VdvSleepModel(cfg.vdv_threshold_mps175, cfg.vdv_window_s)
)
