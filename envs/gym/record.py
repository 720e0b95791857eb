"""Trip records: the single hand-off between simulation and analysis (``docs/architecture.md``).

A :class:`TripRecord` holds a per-section table (one row per driven section, with the paper's
14-number state vector, the level, ETA, ATA, ε, reward and wake-up) and, when requested,
per-tick arrays named by :data:`TICK_FIELDS` (defined in :mod:`envs.schema`). ``meta``
holds the trip seed, the traffic setting (``setting_index``, an index into
:mod:`envs.settings`), the config (the :class:`envs.config.EnvConfig`, as JSON) and package
versions. Records are saved as ``<stem>.sections.parquet`` + ``<stem>.ticks.npz`` +
``<stem>.meta.json``, each written atomically.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from envs.io import atomic_write_npz, atomic_write_parquet, atomic_write_text
from envs.schema import TICK_FIELDS

__all__ = [
    "EARLY_END_REASONS",
    "END_REASONS",
    "SECTION_FIELDS",
    "STATE_FIELDS",
    "TICK_FIELDS",
    "TripRecord",
    "early_end_mask",
]

#: The paper's state vector V_i (eq. state), in order, with SI units in the names.
STATE_FIELDS = (
    "m_max_mps2",  # M_max: max sensed wrist acceleration magnitude
    "m_avg_mps2",  # M_avg: mean sensed wrist acceleration magnitude
    "n_acc",  # N_acc: acceleration cycles (accelerate after braking)
    "n_trn",  # N_trn: turn-signal activations (lane changes, junction turns)
    "w_max_rad",  # W: max |steering-wheel angle|
    "s_avg_mps",  # S_avg: mean speed
    "s_lmt_mps",  # S_lmt: posted limit (length-weighted mean)
    "n_lt",
    "n_rt",
    "n_st",
    "s_lmt_next_mps",
    "n_lt_next",
    "n_rt_next",
    "n_st_next",
)

#: Why a section ended (its ``end_reason``): at its checkpoint, at the route's end, on a
#: deadlock (the ego did not advance 1 m in 300 s), at its time wall (``sim.max_section_time_s``
#: + 10 × its ETA; envs.sim.backend), or because the low-level controller gave up.
END_REASONS = ("checkpoint", "route_end", "deadlock", "time_wall", "controller_failed")
#: The reasons that cut a section before its checkpoint (an early end: its ATA is no arrival).
EARLY_END_REASONS = ("deadlock", "time_wall")

#: Further per-section columns.
SECTION_FIELDS = (
    "section",
    "level",
    "level_requested",
    "start_m",
    "end_m",
    "eta_s",
    "ata_s",
    "eps",
    "reward",
    "woke",
    "wake_time_s",
    "peak_wrist_true_mps2",
    "peak_wrist_sensed_mps2",
    "collisions",
    "traffic_collisions",
    "min_ttc_s",
    "timeout",
    "fallbacks",
    "aeb_events",
    "decision_time_s",
    "controller_failed",  # the low-level controller gave up in this section (episode ended)
    "end_reason",  # END_REASONS; "timeout" is True for the EARLY_END_REASONS
    "shield_decisions",  # the comfort shield's decisions in the section (0: shield off)
    "shield_interventions",  # ... those that changed the seated command
    "shield_infeasible",  # ... those where no command met the comfort bound
    *STATE_FIELDS,
)


def early_end_mask(sections: pd.DataFrame) -> np.ndarray:
    """Per section row: it ended early (:data:`EARLY_END_REASONS`). A record written before
    the ``end_reason`` column counts its ``timeout`` sections."""
    if "end_reason" in sections.columns:
        return np.isin(sections["end_reason"].astype(str).to_numpy(), EARLY_END_REASONS)
    if "timeout" in sections.columns:
        return np.asarray(sections["timeout"], dtype=bool)
    return np.zeros(len(sections), dtype=bool)


@dataclass
class TripRecord:
    """One finished (or ended) trip."""

    sections: pd.DataFrame
    ticks: dict[str, np.ndarray] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    # --- trip-level facts used by the metrics ---------------------------------
    @property
    def woke(self) -> bool:
        return bool(self.sections["woke"].any()) if len(self.sections) else False

    @property
    def early_ends(self) -> int:
        """Sections that ended early (:func:`early_end_mask`): a deadlock or the time wall."""
        return int(early_end_mask(self.sections).sum())

    @property
    def final_row(self) -> int:
        """Row of the paper's final checkpoint: the first waking section's (where the paper's
        episode terminates; ``sleep.on_wake = "continue"`` drives on past it), else the last."""
        woke = np.asarray(self.sections["woke"], dtype=bool)
        return int(np.argmax(woke)) if woke.any() else len(self.sections) - 1

    @property
    def final_eta_s(self) -> float:
        """ETA at the paper's final checkpoint (:attr:`final_row`), s from trip start."""
        return float(self.sections["eta_s"].iloc[self.final_row])

    @property
    def final_ata_s(self) -> float:
        """ATA at the paper's final checkpoint (:attr:`final_row`), s from trip start."""
        return float(self.sections["ata_s"].iloc[self.final_row])

    @property
    def end_eta_s(self) -> float:
        """ETA at the last driven checkpoint (the route's end for a whole trip), s."""
        return float(self.sections["eta_s"].iloc[-1])

    @property
    def end_ata_s(self) -> float:
        """ATA at the last driven checkpoint (the route's end for a whole trip), s."""
        return float(self.sections["ata_s"].iloc[-1])

    def save(self, stem: str | Path) -> None:
        stem = Path(stem)
        atomic_write_parquet(stem.with_suffix(".sections.parquet"), self.sections)
        if self.ticks is not None:
            atomic_write_npz(stem.with_suffix(".ticks.npz"), **self.ticks)
        # meta last: its presence marks a complete record
        atomic_write_text(
            stem.with_suffix(".meta.json"), json.dumps(self.meta, indent=1, default=_json_default)
        )

    @classmethod
    def load(cls, stem: str | Path) -> TripRecord:
        stem = Path(stem)
        meta_path = stem.with_suffix(".meta.json")
        if not meta_path.is_file():
            raise FileNotFoundError(f"no complete trip record at {stem} (missing {meta_path.name})")
        sections = pd.read_parquet(stem.with_suffix(".sections.parquet"))
        ticks_path = stem.with_suffix(".ticks.npz")
        ticks = None
        if ticks_path.is_file():
            with np.load(ticks_path) as z:
                ticks = {k: z[k] for k in z.files}
        return cls(sections=sections, ticks=ticks, meta=json.loads(meta_path.read_text()))


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"not JSON serialisable: {type(obj)}")
