"""The benchmark runner: controllers × traffic settings × trip seeds, on identical trips.

Every controller drives the same trips: a trip is (setting, seed), and the seed fixes the
route, traffic, signals and sensor noise whatever the controller does. Each finished trip
is written atomically as ``trips/<config id>/<key>.json`` (a re-run under the same env config
resumes and skips it; a changed config re-runs every trip); at the end
the tidy table ``results.parquet`` / ``results.csv`` (one row per trip), ``summary.csv`` (per
controller, with 95 % confidence intervals) and ``manifest.json`` (config, seeds, versions)
are written. Trip records for figures are kept for the first ``keep_records`` seeds.
"""

from __future__ import annotations

import hashlib
import json
import re
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from envs.config import EnvConfig, make_env_config
from envs.io import atomic_write_parquet, atomic_write_text


@dataclass(frozen=True)
class TripKey:
    controller: str
    setting: int | None
    seed: int

    @property
    def slug(self) -> str:
        ctrl = re.sub(r"[^A-Za-z0-9._=-]+", "_", self.controller)
        return f"{ctrl}__s{'none' if self.setting is None else self.setting}__{self.seed}"


def _env_for(cfg: EnvConfig, setting: int | None) -> EnvConfig:
    data = cfg.model_dump(mode="json")
    data["traffic"]["setting_index"] = setting
    data["record_ticks"] = True  # comfort metrics need the per-tick signals
    # drive on after a wake-up: the table gets the paper's late rate (at the first wake-up's
    # checkpoint) and the whole route's (docs/evaluation.md#whole-route-lateness)
    data["sleep"]["on_wake"] = "continue"
    return make_env_config(data)


def run_trip(
    key: TripKey, config_json: str, records_dir: str | None = None, plugins: tuple[str, ...] = ()
) -> dict[str, Any]:
    """Drive one trip with one controller; returns its results row (metrics + keys)."""
    from analysis.metrics import trip_metrics
    from controllers.episode import run_episode
    from controllers.registry import load_plugins, make, split_label
    from envs.env import SleepCruiseEnv
    from envs.seeding import controller_seed

    load_plugins(list(plugins))
    cfg = _env_for(EnvConfig.model_validate_json(config_json), key.setting)
    ctrl = make(key.controller)
    env = SleepCruiseEnv(cfg)
    t_wall = time.perf_counter()
    ctrl_seed = controller_seed(key.setting, key.seed, split_label(key.controller)[1])
    episode = run_episode(
        ctrl,
        env,
        seed=key.seed,
        record_meta={"controller": key.controller, "controller_seed": ctrl_seed},
        controller_seed=ctrl_seed,
    )
    record = episode.record
    row: dict[str, Any] = {
        "controller": ctrl.label or key.controller,
        "spec": split_label(key.controller)[1],
        "setting": key.setting,
        "seed": key.seed,
    }
    row.update(trip_metrics(record, cfg.sleep.threshold_mps2, dt_s=cfg.sim.dt_s))
    row["act_time_ms_mean"] = float(np.mean(episode.act_times_s) * 1e3)
    row["mean_level"] = float(record.sections["level"].mean())
    row["final_eta_s"] = record.final_eta_s
    row["final_ata_s"] = record.final_ata_s
    row["route_eta_s"] = float(env.scenario.eta_s[-1])
    row["wall_s"] = time.perf_counter() - t_wall
    row.update(solver_stats(env.low_level))
    if records_dir is not None:
        record.save(Path(records_dir) / key.slug)
    return row


def solver_stats(low_level: Any) -> dict[str, Any]:
    """Solve-time, iteration and fallback statistics of an optimising low-level controller
    (if any): per-trip fallbacks per category (``fallbacks_<category>``), standstill
    ``holds``, whether it gave up (``controller_failed``) and whether it is an ``oracle``."""
    times = np.asarray(getattr(low_level, "solve_times_s", []) or [], dtype=float)
    by_cat = getattr(low_level, "fallbacks_by_category", None)
    if times.size == 0 and by_cat is None:
        return {}
    iters = np.asarray(getattr(low_level, "iterations", []) or [np.nan], dtype=float)
    nan = float("nan")
    limit = getattr(getattr(low_level, "options", None), "max_consecutive_fallbacks", None)
    consecutive = int(getattr(low_level, "consecutive_fallbacks", 0))
    row: dict[str, Any] = {
        "solve_ms_median": float(np.median(times) * 1e3) if times.size else nan,
        "solve_ms_p95": float(np.percentile(times, 95) * 1e3) if times.size else nan,
        "solve_ms_max": float(times.max() * 1e3) if times.size else nan,
        "solver_iterations_mean": float(np.nanmean(iters)) if np.isfinite(iters).any() else nan,
        "solves": int(times.size),
        "holds": int(getattr(low_level, "holds", 0)),
        "controller_failed": bool(limit is not None and consecutive >= limit),
        "oracle": bool(getattr(low_level, "wants_true_state", False)),
    }
    for cat, count in (by_cat or {}).items():
        row[f"fallbacks_{cat}"] = int(count)
    return row


def config_id(config_json: str) -> str:
    """Short hash of the env config: finished trips are reused only under the same config."""
    return hashlib.sha1(config_json.encode()).hexdigest()[:12]


def _trip_path(out: Path, key: TripKey, cfg_id: str) -> Path:
    return out / "trips" / cfg_id / f"{key.slug}.json"


def run_comparison(
    controllers: list[str],
    settings: list[int | None],
    seeds: list[int],
    out_dir: str | Path,
    env_config: EnvConfig | dict | None = None,
    workers: int | None = None,
    keep_records: int = 2,
    progress: bool = True,
    ray_address: str | None = None,
    plugins: tuple[str, ...] = (),
) -> pd.DataFrame:
    """Run (or resume) a comparison and return the results table (one row per trip)."""
    from tqdm import tqdm

    from controllers.registry import load_plugins, make

    load_plugins(list(plugins))
    for spec in controllers:  # refuse bad specs before any work starts
        make(spec)
    cfg = make_env_config(env_config)
    config_json = cfg.model_dump_json()
    cfg_id = config_id(config_json)
    out = Path(out_dir)
    (out / "trips" / cfg_id).mkdir(parents=True, exist_ok=True)
    records = out / "records"
    records.mkdir(exist_ok=True)
    keys = [TripKey(c, s, int(seed)) for c in controllers for s in settings for seed in seeds]
    todo = [k for k in keys if not _trip_path(out, k, cfg_id).is_file()]
    keep = set(sorted(seeds)[:keep_records])
    bar = tqdm(
        total=len(keys),
        initial=len(keys) - len(todo),
        desc="trips",
        unit="trip",
        disable=not progress,
    )

    def finish(key: TripKey, row: dict[str, Any]) -> None:
        atomic_write_text(_trip_path(out, key, cfg_id), json.dumps(row, default=_json_num))
        bar.update(1)

    def rec_dir(key: TripKey) -> str | None:
        return str(records) if key.seed in keep else None

    if ray_address is not None:
        _run_ray(todo, config_json, rec_dir, finish, ray_address, plugins)
    elif (workers or 1) <= 1 or len(todo) <= 1:
        for key in todo:
            finish(key, run_trip(key, config_json, rec_dir(key), plugins))
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = {pool.submit(run_trip, k, config_json, rec_dir(k), plugins): k for k in todo}
            for fut in as_completed(futures):
                finish(futures[fut], fut.result())
    bar.close()
    df = collect(out, keys, cfg_id)
    write_tables(out, df, cfg, controllers, settings, seeds)
    return df


def _run_ray(todo, config_json, rec_dir, finish, address: str, plugins) -> None:
    try:
        import ray
    except ImportError:
        raise RuntimeError("--ray needs Ray: pip install 'sleepcruise[ray]'") from None
    ray.init(address=None if address in ("", "local") else address, ignore_reinit_error=True)
    remote = ray.remote(run_trip)
    refs = {remote.remote(k, config_json, rec_dir(k), plugins): k for k in todo}
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending)
        for ref in done:
            finish(refs[ref], ray.get(ref))


def _json_num(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(type(x))


def collect(out: Path, keys: list[TripKey], cfg_id: str) -> pd.DataFrame:
    rows = [json.loads(_trip_path(out, k, cfg_id).read_text()) for k in keys]
    df = pd.DataFrame(rows)
    from analysis.metrics import comfort_classes

    if len(df):
        df["class"] = comfort_classes(df.rel_max_movement, df.late_rate)
    return df


def write_tables(out: Path, df: pd.DataFrame, cfg: EnvConfig, controllers, settings, seeds) -> None:
    from analysis.stats import controller_summary
    from envs.env import package_versions

    atomic_write_parquet(out / "results.parquet", df)
    atomic_write_text(out / "results.csv", df.to_csv(index=False))
    summary = controller_summary(df)
    atomic_write_text(out / "summary.csv", summary.to_csv(index=False))
    manifest = {
        "controllers": controllers,
        "settings": settings,
        "seeds": [int(s) for s in seeds],
        "env_config": cfg.model_dump(mode="json"),
        "config_id": config_id(cfg.model_dump_json()),
        "versions": package_versions(),
        "written_unix_s": time.time(),
        "trips": len(df),
    }
    atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=1))


def load_results(out_dir: str | Path) -> pd.DataFrame:
    path = Path(out_dir) / "results.parquet"
    if not path.is_file():
        raise FileNotFoundError(
            f"no results in {out_dir} (expected results.parquet): run `sleepcruise evaluate` first"
        )
    return pd.read_parquet(path)


__all__ = ["TripKey", "run_trip", "run_comparison", "load_results"]
