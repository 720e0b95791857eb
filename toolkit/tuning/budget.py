"""The CPU-hour budget of a study: what each trial spent, and what the study has spent.

A trial's CPU time is the CPU time of this process (all its threads: PPO's training and the
validation trips alike) plus that of its finished child processes, measured from the trial's
start; it is stored in the trial's user attribute ``cpu_s`` at every intermediate report and
at the end, so every process sharing the study sees what the others spent, and a trial killed
part-way still counts what it spent up to its last report.
"""

from __future__ import annotations

import math
import resource
import time
from typing import Any

CPU_ATTR = "cpu_s"


def cpu_clock() -> float:
    """CPU seconds of this process and its waited-for children, so far."""
    own = time.process_time()
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own + kids.ru_utime + kids.ru_stime


def check_budget(budget_cpu_h: float | None) -> float | None:
    """The budget in CPU seconds (None: no budget); a negative, zero or non-finite one is one
    line naming it."""
    if budget_cpu_h is None:
        return None
    if isinstance(budget_cpu_h, bool) or not (math.isfinite(float(budget_cpu_h))
                                              and float(budget_cpu_h) > 0):
        raise ValueError(f"--budget-cpu-h = {budget_cpu_h!r}: allowed a number of CPU hours "
                         "> 0 (or leave it out for no budget)")
    return float(budget_cpu_h) * 3600.0


def spent_cpu_s(study: Any) -> float:
    """CPU seconds every trial of ``study`` has spent (all states, all processes)."""
    return float(sum(float(t.user_attrs.get(CPU_ATTR, 0.0))
                     for t in study.get_trials(deepcopy=False)))
