"""The evaluation protocol: named splits of trips (traffic setting × trip seed) with held-out tests.

Three splits, disjoint in settings **and** in seeds (docs/evaluation.md#held-out-trips):

* ``train`` — where agents are trained and baselines tuned (:func:`tune_fixed_level`);
* ``validation`` — for choosing among tuned candidates (early stopping, hyper-parameters);
* ``test`` — held out: reported results only, never seen while training or tuning.

**Rule.** Each setting of the family 0–199 (:func:`envs.settings.traffic_setting`) has a road
roughness class (``none``/``A``/``B``) and a traffic-density band (``low``/``mid``/``high``:
thirds of the family's density range, :data:`DENSITY_RANGE`). The 9 strata (class × band)
are visited in the Latin-square order :data:`STRATUM_ORDER`, whose every 3 consecutive strata
cover all classes and all bands; within a stratum, settings come in the order of a seeded
shuffle (:data:`PROTOCOL_SEED`). The splits draw in the order test, validation, train,
round-robin over the strata, each from the settings not yet drawn; setting 0 is reserved for
``train`` (the reproduction's agents train on it, ``toolkit.repro.options.Fig3Options.setting``).
Every split of ≥ 3 drawn settings therefore holds every class and band the family has.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from envs.settings import traffic_setting

#: Seed of the shuffle inside each stratum (changing it changes every split).
PROTOCOL_SEED = 20251212
#: The settings the splits are drawn from.
FAMILY_SIZE = 200
#: Density range of the settings family (veh/km, ``envs.settings.traffic_setting``).
DENSITY_RANGE = (2.0, 18.0)
DENSITY_BANDS = ("low", "mid", "high")
ROUGHNESS_CLASSES = ("none", "A", "B")
#: Strata in Latin-square order: any 3 consecutive cover every class and every band.
STRATUM_ORDER = (
    ("none", "low"), ("A", "mid"), ("B", "high"),
    ("none", "mid"), ("A", "high"), ("B", "low"),
    ("none", "high"), ("A", "low"), ("B", "mid"),
)
#: Setting kept for ``train`` (where the reproduction trains its agents).
TRAIN_SETTING = 0
#: name → (number of settings, trip seeds, description), in drawing order.
SPLIT_SIZES: dict[str, tuple[int, tuple[int, ...], str]] = {
    "test": (10, tuple(range(1000, 1010)),
             "held out: reported results only; never used to train or tune"),
    "validation": (5, tuple(range(500, 504)),
                   "choosing among tuned candidates (hyper-parameters, early stopping)"),
    "train": (10, tuple(range(10)),
              "training agents and tuning baselines (BestFixed); includes setting 0"),
}


@dataclass(frozen=True)
class Split:
    """A named set of trips: every ``settings`` × every ``seeds``."""

    name: str
    settings: tuple[int, ...]
    seeds: tuple[int, ...]
    description: str

    @property
    def n_trips(self) -> int:
        return len(self.settings) * len(self.seeds)

    def subset(self, n_settings: int, n_seeds: int) -> Split:
        """The first ``n_settings`` settings × first ``n_seeds`` seeds (a quick run)."""
        return Split(self.name, self.settings[:n_settings], self.seeds[:n_seeds],
                     f"{self.description} (first {n_settings} settings × {n_seeds} seeds)")


def density_band(density_veh_per_km: float) -> str:
    """``low``/``mid``/``high``: which third of :data:`DENSITY_RANGE` a density falls in."""
    lo, hi = DENSITY_RANGE
    k = int(np.clip((density_veh_per_km - lo) / (hi - lo) * 3, 0, 2))
    return DENSITY_BANDS[k]


def setting_stratum(index: int) -> tuple[str, str]:
    """(roughness class, density band) of traffic setting ``index``."""
    s = traffic_setting(index)
    return s["vehicle"]["roughness"], density_band(s["traffic"]["density_veh_per_km"])


@cache
def _splits() -> dict[str, Split]:
    order = np.random.default_rng(PROTOCOL_SEED).permutation(FAMILY_SIZE)
    strata: dict[tuple[str, str], list[int]] = {s: [] for s in STRATUM_ORDER}
    for i in order:
        if int(i) != TRAIN_SETTING:
            strata[setting_stratum(int(i))].append(int(i))
    out: dict[str, Split] = {}
    for name, (n, seeds, text) in SPLIT_SIZES.items():
        n_draw = n - (name == "train")
        chosen: list[int] = [TRAIN_SETTING] if name == "train" else []
        k = 0
        while len(chosen) < n and any(strata.values()):
            stratum = strata[STRATUM_ORDER[k % len(STRATUM_ORDER)]]
            if stratum and n_draw > 0:
                chosen.append(stratum.pop(0))
                n_draw -= 1
            k += 1
        out[name] = Split(name, tuple(chosen), seeds, text)
    return out


def split_names() -> list[str]:
    return ["train", "validation", "test"]


def get_split(name: str) -> Split:
    """The split called ``name`` (``train``, ``validation`` or ``test``)."""
    try:
        return _splits()[name]
    except KeyError:
        raise ValueError(f"split {name!r}: unknown; available: {split_names()}") from None


def format_splits() -> str:
    """Every split as text: name, trips, settings with their strata, seeds, description."""
    lines = []
    for name in split_names():
        s = get_split(name)
        strata = ", ".join(f"{i} ({'/'.join(setting_stratum(i))})" for i in s.settings)
        lines += [f"{name}: {len(s.settings)} settings × {len(s.seeds)} seeds = {s.n_trips} "
                  f"trips — {s.description}",
                  f"  settings (roughness/density band): {strata}",
                  f"  seeds: {s.seeds[0]}–{s.seeds[-1]}"]
    return "\n".join(lines)


#: The fixed levels :func:`tune_fixed_level` chooses among.
FIXED_LEVELS = tuple(range(11))


def best_fixed_spec(level: int) -> str:
    """The labelled spec of the tuned constant baseline: ``BestFixed<k>=actn:<k>`` (labels may
    not hold ``(`` or ``:``, ``controllers.registry.split_label``)."""
    return f"BestFixed{int(level)}=actn:{int(level)}"


def tune_fixed_level(
    split: str | Split = "train",
    out_dir: str | Path = "results/tune_fixed",
    *,
    env_config: Any = None,
    settings: Sequence[int] | None = None,
    seeds: Sequence[int] | None = None,
    levels: Sequence[int] = FIXED_LEVELS,
    workers: int = 1,
    progress: bool = True,
) -> tuple[int, pd.DataFrame]:
    """The fixed level with the highest mean episode return (the paper's objective, §III-D:
    rewards until the first wake-up, the runner's ``accumulated_reward``,
    :func:`analysis.metrics.episode_return`) on ``split``'s trips (or ``settings`` × ``seeds``
    if given), and the table behind it.

    Runs ``actn:<k>`` for every k in ``levels`` through :func:`toolkit.runner.run_comparison`
    into ``<out_dir>/config-<id>/`` (resumable; one folder per env config). Table: one row per
    level with ``spec``, ``level``, ``n_trips``, ``reward_mean`` / ``reward_std`` (episode
    return), ``reward_route_mean`` (whole route), ``wake_rate``, ``late_rate_mean``; ties go
    to the lower (gentler) level.
    """
    from envs.config import make_env_config
    from toolkit.runner import config_id, run_comparison

    sp = get_split(split) if isinstance(split, str) else split
    sets = [int(s) for s in (settings if settings is not None else sp.settings)]
    seed_list = [int(s) for s in (seeds if seeds is not None else sp.seeds)]
    env_config = make_env_config(env_config)
    out = Path(out_dir) / f"config-{config_id(env_config.model_dump_json())}"
    specs = [f"actn:{int(k)}" for k in levels]
    df = run_comparison(specs, list(sets), seed_list, out, env_config=env_config,
                        workers=workers, progress=progress, keep_records=0)
    rows = []
    for spec, k in zip(specs, levels, strict=True):
        g = df[df["spec"] == spec]
        r = np.asarray(g["accumulated_reward"], dtype=float)
        rows.append({"spec": spec, "level": int(k), "n_trips": len(r),
                     "reward_mean": float(r.mean()),
                     "reward_std": float(r.std(ddof=1)) if len(r) > 1 else float("nan"),
                     "reward_route_mean": float(g["accumulated_reward_route"].mean()),
                     "wake_rate": float(g["woke"].mean()),
                     "late_rate_mean": float(g["late_rate"].mean())})
    table = pd.DataFrame(rows)
    best = int(table.loc[table["reward_mean"].idxmax(), "level"])
    return best, table


__all__ = ["Split", "get_split", "split_names", "setting_stratum", "density_band",
           "format_splits", "tune_fixed_level", "best_fixed_spec"]
