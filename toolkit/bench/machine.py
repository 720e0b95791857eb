"""What a benchmark records about the machine it ran on, and about the map it drove."""

from __future__ import annotations

import os
import platform
from typing import Any


def machine() -> dict[str, Any]:
    """Python version, CPU architecture and CPU count."""
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
    }


def map_of(config: Any) -> dict[str, Any]:
    """The map a benchmark drove, for its result's ``map`` field
    (:func:`envs.map_kinds.map_record` of an :class:`envs.config.EnvConfig`'s map; the same
    record as the CLI's ``--json`` outputs)."""
    from envs.map_kinds import map_record

    return map_record(config.map)
