"""Sensitivity of the baseline claims to the invented parts of the world (docs/evaluation.md).

The claims decidable without agents (Actn8 wakes most, Actn2 latest, Rand between;
:func:`analysis.claims.paper_claims`) are rerun while one invented or uncertain part at a time
is moved away from its default (:data:`VARIANTS`):

* the wake threshold on |α_wrist| (``sleep.threshold_mps2``: 1.5 / 2 / 2.5 m/s²);
* the level ramps of the acceleration bound and the curve lateral acceleration
  (``autopilot.profile``: the ``intended`` profile with other ramps, written as JSON profile
  files into ``<out>/profiles/`` so that every worker process reads the same one), including
  ramps below the 2 m/s² wake threshold at every level;
* the wrist form (``wrist.form``: ``physical`` / ``paper``);
* the sleep model (``sleep.model``: window peak ``paper`` / vibration dose ``vdv``).

Each variant is one :func:`toolkit.runner.run_comparison` into ``<out>/<variant>/``
(resumable), judged by :func:`analysis.claims.evaluate_claims` (``claims.csv`` there).
The table claim × variant → holds / refuted / undecided / n/a is written to
``<out>/sensitivity.csv`` and ``.md``, and drawn to ``<out>/fig_sensitivity.png/.pdf``.
"""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from envs.config import make_env_config
from envs.io import atomic_write_text
from envs.vehicle.profiles import INTENDED

#: The controllers the baseline claims need.
BASELINES = ("actn:2", "actn:8", "rand")


class Variant(BaseModel):
    """One departure from the default world: config ``overrides`` (nested EnvConfig fields)
    and, optionally, level ramps of the default profile (``profile``: LinearProfile fields,
    e.g. ``{"max_accel_mps2": [0.5, 1.5]}``, (value at level 0, at level 10))."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(..., pattern=r"^[A-Za-z0-9._-]+$", description="folder and column name")
    description: str
    overrides: dict[str, dict[str, Any]] = Field(default_factory=dict)
    profile: dict[str, tuple[float, float]] = Field(default_factory=dict)


#: Every variant, one invented part moved at a time from the default (first).
VARIANTS: tuple[Variant, ...] = (
    Variant(name="default", description="the project's defaults"),
    Variant(name="wake-1.5", description="wake threshold 1.5 m/s²",
            overrides={"sleep": {"threshold_mps2": 1.5}}),
    Variant(name="wake-2.5", description="wake threshold 2.5 m/s²",
            overrides={"sleep": {"threshold_mps2": 2.5}}),
    Variant(name="accel-0.5-1.5", description="acceleration bound 0.5→1.5 m/s² (below wake)",
            profile={"max_accel_mps2": (0.5, 1.5)}),
    Variant(name="lat-1.0-1.8", description="curve lateral acceleration 1.0→1.8 m/s²",
            profile={"curve_lat_accel_mps2": (1.0, 1.8)}),
    Variant(name="ramps-below-wake",
            description="both ramps below the 2 m/s² wake threshold at every level",
            profile={"max_accel_mps2": (0.5, 1.5), "curve_lat_accel_mps2": (1.0, 1.8)}),
    Variant(name="ramps-steep", description="acceleration 0.5→3.0, lateral 1.0→3.0 m/s²",
            profile={"max_accel_mps2": (0.5, 3.0), "curve_lat_accel_mps2": (1.0, 3.0)}),
    Variant(name="wrist-paper", description="the paper's wrist form (α_car counted twice)",
            overrides={"wrist": {"form": "paper"}}),
    Variant(name="sleep-vdv", description="vibration-dose sleep model (ISO 2631-1 VDV)",
            overrides={"sleep": {"model": "vdv"}}),
)


def variant_names() -> list[str]:
    return [v.name for v in VARIANTS]


def get_variants(names: Sequence[str] | None = None) -> list[Variant]:
    """The named variants (default: all), in :data:`VARIANTS` order; ValueError if unknown."""
    if names is None:
        return list(VARIANTS)
    unknown = sorted(set(names) - set(variant_names()))
    if unknown:
        raise ValueError(f"unknown variant(s) {unknown}; available: {variant_names()}")
    return [v for v in VARIANTS if v.name in set(names)]


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def variant_config(variant: Variant, base: dict[str, Any] | None, out_dir: Path) -> dict[str, Any]:
    """The env config (a validated dict) of ``variant`` on top of ``base``; a profile variant
    writes its profile to ``<out_dir>/profiles/<name>-<hash>.json`` and names that file."""
    data = _merge(base or {}, variant.overrides)
    if variant.profile:
        prof = INTENDED.model_copy(update={"name": f"intended-{variant.name}",
                                           "description": variant.description,
                                           **variant.profile})
        text = json.dumps(prof.model_dump(mode="json"), indent=1)
        digest = hashlib.sha1(text.encode()).hexdigest()[:8]  # new ramps, new file, new trips
        path = (Path(out_dir) / "profiles" / f"{variant.name}-{digest}.json").resolve()
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.is_file() or path.read_text() != text:
            atomic_write_text(path, text)
        data = _merge(data, {"autopilot": {"profile": str(path)}})
    return make_env_config(data).model_dump(mode="json")


@dataclass(frozen=True)
class SensitivityOptions:
    """Trips, folder and scale of a sensitivity run. ``n_boot``: bootstrap resamples of the
    claims' tests (:func:`analysis.claims.evaluate_claims`)."""

    out: Path = Path("results/sensitivity")
    settings: tuple[int, ...] = ()
    seeds: tuple[int, ...] = ()
    env: dict[str, Any] | None = None
    variants: tuple[str, ...] | None = None
    workers: int = 2
    n_boot: int = 2000
    progress: bool = True
    controllers: tuple[str, ...] = field(default=BASELINES)


def default_trips(quick: bool) -> tuple[tuple[int, ...], tuple[int, ...], dict[str, Any] | None]:
    """(settings, seeds, env) of the protocol's held-out ``test`` split; quick: its first
    2 settings × 2 seeds on 1.5 km routes."""
    from toolkit.protocol import get_split

    test = get_split("test")
    if quick:
        return test.settings[:2], test.seeds[:2], {"route": {"length_m": 1500.0}}
    return test.settings, test.seeds, None


def run_sensitivity(opts: SensitivityOptions) -> pd.DataFrame:
    """Run every variant and judge its claims; the table claim × variant → verdict (rows in
    claim order, columns in variant order). Writes ``sensitivity.csv`` / ``.md``,
    ``fig_sensitivity.png/.pdf`` and each variant's ``claims.csv``."""
    from analysis.claims import evaluate_claims
    from toolkit.runner import run_comparison

    out = Path(opts.out)
    variants = get_variants(opts.variants)
    columns: dict[str, dict[str, str]] = {}
    for v in variants:
        cfg = variant_config(v, opts.env, out)
        if opts.progress:
            print(f"variant {v.name}: {v.description}", flush=True)
        df = run_comparison(list(opts.controllers), list(opts.settings), list(opts.seeds),
                            out / v.name, env_config=cfg, workers=opts.workers,
                            progress=opts.progress, keep_records=0)
        claims = evaluate_claims(df, n_boot=opts.n_boot)
        atomic_write_text(out / v.name / "claims.csv", claims.to_csv(index=False))
        columns[v.name] = dict(zip(claims["claim"], claims["verdict"], strict=False))
    table = pd.DataFrame(columns)
    table.index.name = "claim"
    atomic_write_text(out / "sensitivity.csv", table.to_csv())
    atomic_write_text(out / "sensitivity.md", format_markdown(table, variants))
    from analysis.figures import fig_sensitivity

    fig_sensitivity(table, out / "fig_sensitivity")
    return table


def format_markdown(table: pd.DataFrame, variants: Sequence[Variant] = ()) -> str:
    """The table as Markdown (claims as rows, variants as columns), then the variants' key."""
    cols = list(table.columns)
    lines = ["| claim | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for claim, row in table.iterrows():
        lines.append(f"| {claim} | " + " | ".join(str(row[c]) for c in cols) + " |")
    if variants:
        lines += ["", *[f"- `{v.name}`: {v.description}" for v in variants]]
    return "\n".join(lines) + "\n"


__all__ = ["Variant", "VARIANTS", "SensitivityOptions", "run_sensitivity", "get_variants",
           "variant_config", "default_trips", "format_markdown"]
