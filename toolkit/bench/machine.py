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
    """The map a benchmark drove, for its result's ``map`` field: ``kind``, ``label`` and the
    ``path`` (a map file) or ``map_seed`` (a generated map) it needs; ``config`` is an
    :class:`envs.config.EnvConfig` (the same record as the CLI's ``--json`` outputs)."""
    from envs.map_kinds import map_kind

    m = config.map
    row = map_kind(m.kind)
    out: dict[str, Any] = {"kind": m.kind, "label": row.label}
    if m.kind == "file":
        out["path"] = m.path
    elif row.seeded:
        out["map_seed"] = m.map_seed
    return out
