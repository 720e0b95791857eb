"""The one warning line every command prints when a trip had an early end.

A section ends early (``end_reason`` ``deadlock`` or ``time_wall``,
:data:`envs.gym.record.EARLY_END_REASONS`) when the ego made no forward progress for the
deadlock window or reached the section's time wall (docs/robustness.md#no-silent-cut-off).
Its ATA is then the time it was cut, not an arrival, so the trip's late rate is only a lower
bound: :func:`trip_warning` (one trip's section table) and :func:`results_warning` (a results
table, one row per trip, with the ``early_ends`` metric) say so in one line, and
:func:`echo_warning` prints such a line on stderr (stdout stays clean for ``--json``).
"""

from __future__ import annotations

import pandas as pd
import typer

from envs.gym.record import early_end_mask

__all__ = ["echo_warning", "results_warning", "trip_warning"]

_WHY = "its ATA is the cut time, not an arrival: the late rate is a lower bound"


def trip_warning(sections: pd.DataFrame) -> str | None:
    """The warning line for one trip's section table, or None without an early end."""
    mask = early_end_mask(sections)
    if not mask.any():
        return None
    cut = sections[mask]
    reasons = cut["end_reason"] if "end_reason" in cut.columns else ["time_wall"] * len(cut)
    parts = [
        f"section {int(sec)} {reason} at {float(ata):.1f} s ({float(start):.0f}–"
        f"{float(end):.0f} m)"
        for sec, reason, ata, start, end in zip(
            cut["section"], reasons, cut["ata_s"], cut["start_m"], cut["end_m"], strict=True
        )
    ]
    n = len(parts)
    return f"warning: {n} section{'s' if n > 1 else ''} ended early: {'; '.join(parts)} — {_WHY}"


def results_warning(results: pd.DataFrame) -> str | None:
    """The warning line for a results table (one row per trip, column ``early_ends``), or
    None when no trip had an early end (or the table predates the column)."""
    if "early_ends" not in results.columns or results.empty:
        return None
    counts = pd.to_numeric(results["early_ends"], errors="coerce").fillna(0).astype(int)
    trips = int((counts > 0).sum())
    if trips == 0:
        return None
    return (
        f"warning: {trips} of {len(results)} trips had an early end ({int(counts.sum())} "
        "sections cut on a deadlock or the time wall; see end_reason in their section tables) "
        f"— {_WHY}"
    )


def echo_warning(line: str | None) -> None:
    """Print a warning line (from :func:`trip_warning` or :func:`results_warning`) on stderr,
    in yellow; nothing for None."""
    if line:
        typer.secho(line, fg=typer.colors.YELLOW, err=True)
