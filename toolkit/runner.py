"""The benchmark runner: controllers × traffic settings × trip seeds, on identical trips.

Every controller drives the same trips: a trip is (setting, seed), and the seed fixes the
route, traffic, signals and sensor noise whatever the controller does. Each finished trip
is written atomically as ``trips/<config id>/<key slug>.json``; a re-run under the same
config resumes and skips it, a changed config re-runs every trip. The config id
(:func:`config_id`) covers the config text, the *contents* of every file it names (map,
route, profile) and the package version; the key slug covers a hash of the full controller
string (label and spec), so two specs never share a file. Per-tick trip records for figures
are kept for the first ``keep_records`` seeds under ``records/<config id>/<key slug>``.

A run holds an exclusive lock on its output folder (``<out>/.lock``, released when the
process ends, however it ends); a second run into the same folder is refused. Temporary
files left by killed runs are swept; a trip file that fails its checks (truncated, empty,
another trip's or another config's, checksum) is named in a warning and re-run.

At the end the tidy table ``results.parquet`` / ``results.csv`` (one row per trip),
``summary.csv`` (per controller, with 95 % confidence intervals) and ``manifest.json``
(config, config id and file hashes, seeds, versions) are written.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import socket
import time
import warnings
from collections.abc import Iterator, Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from envs.config import ConfigError, EnvConfig, make_env_config
from envs.io import TMP_PREFIX, TMP_SUFFIX, atomic_write_parquet, atomic_write_text

#: Trip files: format name and version (version 1 was the bare results row).
TRIP_FORMAT = "sleepcruise-trip"
TRIP_FORMAT_VERSION = 2
#: The output folder's lock file.
LOCK_NAME = ".lock"
_TMP_NAME = re.compile(
    rf"^{re.escape(TMP_PREFIX)}.+{re.escape(TMP_SUFFIX)}(\.[A-Za-z0-9]+)?$"
)


class OutputFolderBusy(ValueError):
    """Another run holds the output folder's lock (a ValueError: a bad ``--out``)."""


class TripFileWarning(UserWarning):
    """A trip file failed its checks and is re-run, or stale temporary files were swept."""


@dataclass(frozen=True)
class TripKey:
    controller: str
    setting: int | None
    seed: int

    @property
    def spec_hash(self) -> str:
        """Hash of the full controller string (label and spec): two specs, two files."""
        return hashlib.sha256(self.controller.strip().encode()).hexdigest()[:12]

    @property
    def slug(self) -> str:
        """File stem: a readable prefix of the controller (no dots: records add suffixes),
        the spec hash, the setting and the seed."""
        ctrl = re.sub(r"[^A-Za-z0-9_=-]+", "_", self.controller.strip())[:48]
        setting = "none" if self.setting is None else self.setting
        return f"{ctrl}-{self.spec_hash}__s{setting}__{self.seed}"


def _env_for(cfg: EnvConfig, setting: int | None) -> EnvConfig:
    data = cfg.model_dump(mode="json")
    data["traffic"]["setting_index"] = setting
    data["record_ticks"] = True  # comfort metrics need the per-tick signals
    # drive on after a wake-up: the table gets the paper's late rate (at the first wake-up's
    # checkpoint) and the whole route's (docs/evaluation.md#whole-route-lateness)
    data["sleep"]["on_wake"] = "continue"
    return make_env_config(data)


def run_trip(
    key: TripKey,
    config_json: str,
    records_dir: str | None = None,
    plugins: tuple[str, ...] = (),
    expected_config_id: str | None = None,
) -> dict[str, Any]:
    """Drive one trip with one controller; returns its results row (metrics + keys).

    ``expected_config_id``: the id the trip will be stored under; refused (RuntimeError) if
    a file the config names has changed since (the row would not belong to that id)."""
    from analysis.metrics import trip_metrics
    from controllers.episode import run_episode
    from controllers.registry import load_plugins, make, split_label
    from envs.gym.env import SleepCruiseEnv
    from envs.seeding import controller_seed

    load_plugins(list(plugins))
    base = EnvConfig.model_validate_json(config_json)
    identity = config_identity(base)
    if expected_config_id is not None and _id_of(identity) != expected_config_id:
        raise RuntimeError(
            f"trip {key.slug}: the files the config names changed during the run "
            f"({_describe_files(identity['files'])}); start the run again"
        )
    _refresh_file_caches(identity["files"])
    cfg = _env_for(base, key.setting)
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


# ------------------------------------------------------------------------------ config ids
def referenced_files(cfg: EnvConfig) -> dict[str, Path]:
    """The files a config names, by field: the map (``map.path`` with ``map.kind = "file"``),
    the route (``route.path``) and a profile file (``autopilot.profile`` ending in .json)."""
    files: dict[str, Path] = {}
    if cfg.map.kind == "file" and cfg.map.path:
        files["map.path"] = Path(cfg.map.path)
    if cfg.route.path:
        files["route.path"] = Path(cfg.route.path)
    if cfg.autopilot.profile.endswith(".json"):
        files["autopilot.profile"] = Path(cfg.autopilot.profile)
    return files


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_digests(cfg: EnvConfig) -> dict[str, dict[str, str]]:
    """``{field: {"path", "sha256"}}`` of the files a config names; a missing file is
    refused (ConfigError naming the field and the path)."""
    out: dict[str, dict[str, str]] = {}
    for field_name, path in referenced_files(cfg).items():
        if not path.is_file():
            raise ConfigError(f"{field_name} = {str(path)!r}: file does not exist")
        out[field_name] = {"path": str(path), "sha256": _sha256_file(path)}
    return out


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("sleepcruise")
    except PackageNotFoundError:
        return "not installed"


def config_identity(config: EnvConfig | str) -> dict[str, Any]:
    """What a trip's results depend on besides the controller and the trip: the config text,
    the contents of the files it names and the package version (what :func:`config_id`
    hashes; written to the manifest)."""
    cfg = EnvConfig.model_validate_json(config) if isinstance(config, str) else config
    return {
        "config_json": cfg.model_dump_json(),
        "files": file_digests(cfg),
        "sleepcruise": _package_version(),
    }


def _id_of(identity: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16]


def config_id(config: EnvConfig | str) -> str:
    """Short hash of the env config (an EnvConfig or its JSON), the contents of every file it
    names and the package version: finished trips are reused only under the same id."""
    return _id_of(config_identity(config))


def _describe_files(files: dict[str, dict[str, str]]) -> str:
    return ", ".join(f"{k} = {v['path']!r}" for k, v in files.items()) or "none"


#: per process: the digest of each referenced file when its cached content was last read
_SEEN_FILES: dict[tuple[str, str], str] = {}


def _refresh_file_caches(files: dict[str, dict[str, str]]) -> None:
    """Drop the in-process caches of maps, routes and models when a file the config names
    has other contents than when this process last used it (the caches key by path)."""
    stale = False
    for field_name, f in files.items():
        key = (field_name, str(Path(f["path"]).resolve()))
        if _SEEN_FILES.get(key) != f["sha256"]:
            stale = True
            _SEEN_FILES[key] = f["sha256"]
    if not stale:
        return
    from envs.sim.scenario import clear_file_caches

    clear_file_caches()


# ------------------------------------------------------------------------------ trip files
def _trip_path(out: Path, key: TripKey, cfg_id: str) -> Path:
    return out / "trips" / cfg_id / f"{key.slug}.json"


def record_stem(out_dir: str | Path, key: TripKey, cfg_id: str | None = None) -> Path:
    """Where a trip's per-tick record lives (:meth:`envs.gym.record.TripRecord.load` takes it);
    ``cfg_id`` None: the config of the folder's last run (its manifest)."""
    out = Path(out_dir)
    if cfg_id is None:
        manifest = out / "manifest.json"
        if not manifest.is_file():
            raise FileNotFoundError(f"no manifest.json in {out}: run the comparison first")
        cfg_id = json.loads(manifest.read_text())["config_id"]
    return out / "records" / str(cfg_id) / key.slug


def load_record(out_dir: str | Path, key: TripKey, cfg_id: str | None = None):
    """A kept trip record of ``out_dir`` (by default of its last run's config)."""
    from envs.gym.record import TripRecord

    return TripRecord.load(record_stem(out_dir, key, cfg_id))


def _row_digest(row: dict[str, Any]) -> str:
    text = json.dumps(row, default=_json_num, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _trip_text(key: TripKey, cfg_id: str, row: dict[str, Any]) -> str:
    doc = {
        "format": TRIP_FORMAT,
        "version": TRIP_FORMAT_VERSION,
        "config_id": cfg_id,
        "controller": key.controller,
        "setting": key.setting,
        "seed": key.seed,
        "row": row,
        "row_sha256": _row_digest(row),
    }
    return json.dumps(doc, default=_json_num)


class _BadTrip(Exception):
    pass


def _read_trip(path: Path, key: TripKey, cfg_id: str) -> dict[str, Any]:
    """The row of a trip file, after its checks; _BadTrip(reason) if any fails."""
    text = path.read_text(errors="replace")
    if not text.strip():
        raise _BadTrip("empty file")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise _BadTrip(f"not valid JSON (truncated?): {err}") from None
    if not isinstance(doc, dict) or doc.get("format") != TRIP_FORMAT:
        raise _BadTrip("not a trip file")
    if doc.get("version") != TRIP_FORMAT_VERSION:
        version = doc.get("version")
        raise _BadTrip(f"trip format version {version!r}, expected {TRIP_FORMAT_VERSION}")
    if doc.get("config_id") != cfg_id:
        raise _BadTrip(f"written under config {doc.get('config_id')!r}, not {cfg_id!r}")
    found = (doc.get("controller"), doc.get("setting"), doc.get("seed"))
    if found != (key.controller, key.setting, key.seed):
        raise _BadTrip(f"holds trip {found}, not {(key.controller, key.setting, key.seed)}")
    row = doc.get("row")
    if not isinstance(row, dict) or doc.get("row_sha256") != _row_digest(row):
        raise _BadTrip("checksum of its row does not match")
    return row


def _check_finished(out: Path, keys: list[TripKey], cfg_id: str) -> list[TripKey]:
    """The keys still to run: missing, or a file that fails its checks (warned, removed)."""
    todo = []
    for key in keys:
        path = _trip_path(out, key, cfg_id)
        if not path.is_file():
            todo.append(key)
            continue
        try:
            _read_trip(path, key, cfg_id)
        except _BadTrip as bad:
            warnings.warn(
                f"trip file {path} is not trusted ({bad}): it is re-run",
                TripFileWarning,
                stacklevel=3,
            )
            path.unlink()
            todo.append(key)
    return todo


# ------------------------------------------------------------------------------ the folder
@contextlib.contextmanager
def output_lock(out: Path) -> Iterator[None]:
    """Hold ``<out>/.lock`` exclusively for the block (``flock``: the system releases it when
    the holder ends, so a killed run leaves no lock behind). Another holder: OutputFolderBusy
    naming the folder and, if known, the holder's pid."""
    import fcntl

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"output folder {str(out)!r}: cannot create it "
                         f"({err.strerror or err}); give a folder you can write to") from None
    fh = open(out / LOCK_NAME, "a+")  # noqa: SIM115 (held across the yield)
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        if err.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            fh.close()
            raise
        fh.seek(0)
        holder = fh.read().strip()
        fh.close()
        who = "another run"
        with contextlib.suppress(ValueError, TypeError, AttributeError):
            info = json.loads(holder)
            who = f"another run (pid {info['pid']} on {info['host']})"
        raise OutputFolderBusy(
            f"output folder {str(out)!r} is in use by {who}: wait for it to finish, or choose "
            "another output folder"
        ) from None
    try:
        fh.seek(0)
        fh.truncate()
        fh.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                             "started_unix_s": time.time()}))
        fh.flush()
        yield
    finally:
        fh.seek(0)
        fh.truncate()
        fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
        fh.close()


def sweep_temporary_files(out: Path) -> list[Path]:
    """Remove the temporary files (``envs.io``'s) that killed runs left in the output folder,
    its ``trips/`` and ``records/``; call with the folder's lock held. Returns them."""
    candidates = [p for p in out.glob(f"{TMP_PREFIX}*") if p.is_file()]
    for sub in ("trips", "records"):
        if (out / sub).is_dir():
            candidates += [p for p in (out / sub).rglob(f"{TMP_PREFIX}*") if p.is_file()]
    swept = [p for p in candidates if _TMP_NAME.match(p.name)]
    for p in swept:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
    if swept:
        names = ", ".join(str(p) for p in swept[:5]) + (" …" if len(swept) > 5 else "")
        warnings.warn(
            f"removed {len(swept)} temporary file(s) left by an interrupted run: {names}",
            TripFileWarning,
            stacklevel=3,
        )
    return swept


def canonical_spec(entry: str) -> tuple:
    """What controller a (possibly labelled) spec names, whatever its label and the order
    of its options: two entries with the same canonical spec drive the same controller."""
    from controllers.registry import parse_spec, split_label

    name, arg, opts = parse_spec(split_label(entry)[1])
    return (name, arg, tuple(sorted(opts.items())))


def _check_unique(controllers: list[str], settings: list[int | None], seeds: list[int]) -> None:
    """Refuse repeated controllers (by label or by spec), settings and seeds: they would
    merge trips into one summary row or count trips twice."""
    from controllers.registry import split_label

    labels: dict[str, str] = {}
    specs: dict[tuple, str] = {}
    for c in controllers:
        label, spec = split_label(c)
        canon = canonical_spec(c)
        if canon in specs:
            raise ValueError(
                f"controllers: spec {spec!r} is given twice ({specs[canon]!r} and {c!r}); "
                "each controller may appear once"
            )
        specs[canon] = c
        if label in labels:
            raise ValueError(
                f"controllers: label {label!r} is given twice ({labels[label]!r} and {c!r}); "
                "give each controller its own label"
            )
        labels[label] = c
    for what, values in (("settings", settings), ("seeds", seeds)):
        seen = set()
        for v in values:
            if v in seen:
                raise ValueError(f"{what}: {v!r} is given twice; each may appear once")
            seen.add(v)


# ------------------------------------------------------------------------------ the run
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
    names: Mapping[str, str] | None = None,
) -> pd.DataFrame:
    """Run (or resume) a comparison and return the results table (one row per trip).

    Refused before any work, with nothing written (the output folder is not even created):
    unknown or repeated controllers (same label or same spec), repeated settings or seeds,
    a missing or bad file named by the config, an unknown profile, everything
    :func:`toolkit.preflight.preflight` checks (output folder, Ray), and an output folder
    another run holds (:class:`OutputFolderBusy`). ``names``: what messages call ``out``,
    ``ray``, ``controllers`` and ``env_config`` (the CLI's flags)."""
    from tqdm import tqdm

    from controllers.registry import load_plugins, make
    from toolkit.preflight import preflight

    controllers = [c.strip() for c in controllers]
    seeds = [int(s) for s in seeds]
    _check_unique(controllers, settings, seeds)
    load_plugins(list(plugins))
    for spec in controllers:  # refuse bad specs before any work starts
        make(spec)
    cfg = make_env_config(env_config)
    preflight(controllers, settings, seeds, out_dir, cfg, ray_address, names)
    config_json = cfg.model_dump_json()
    identity = config_identity(cfg)
    cfg_id = _id_of(identity)
    out = Path(out_dir)
    with output_lock(out):
        sweep_temporary_files(out)
        (out / "trips" / cfg_id).mkdir(parents=True, exist_ok=True)
        records = out / "records" / cfg_id
        records.mkdir(parents=True, exist_ok=True)
        keys = [TripKey(c, s, seed) for c in controllers for s in settings for seed in seeds]
        todo = _check_finished(out, keys, cfg_id)
        keep = set(sorted(seeds)[:keep_records])
        bar = tqdm(
            total=len(keys),
            initial=len(keys) - len(todo),
            desc="trips",
            unit="trip",
            disable=not progress,
        )

        def finish(key: TripKey, row: dict[str, Any]) -> None:
            atomic_write_text(_trip_path(out, key, cfg_id), _trip_text(key, cfg_id, row))
            bar.update(1)

        def rec_dir(key: TripKey) -> str | None:
            return str(records) if key.seed in keep else None

        def args(key: TripKey) -> tuple:
            return key, config_json, rec_dir(key), plugins, cfg_id

        if ray_address is not None:
            _run_ray(todo, args, finish, ray_address)
        elif (workers or 1) <= 1 or len(todo) <= 1:
            for key in todo:
                finish(key, run_trip(*args(key)))
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                futures = {pool.submit(run_trip, *args(k)): k for k in todo}
                for fut in as_completed(futures):
                    finish(futures[fut], fut.result())
        bar.close()
        df = collect(out, keys, cfg_id)
        write_tables(out, df, cfg, controllers, settings, seeds, identity)
    if progress:  # every command that drives trips through the runner says so in one line
        from toolkit.early_end import echo_warning, results_warning

        echo_warning(results_warning(df))
    return df


def _run_ray(todo, args, finish, address: str) -> None:
    try:
        import ray
    except ImportError:
        raise RuntimeError("--ray needs Ray: pip install 'sleepcruise[ray]'") from None
    ray.init(address=None if address in ("", "local") else address, ignore_reinit_error=True)
    remote = ray.remote(run_trip)
    refs = {remote.remote(*args(k)): k for k in todo}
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
    """The results table of ``keys`` from their (checked) trip files."""
    rows = []
    for k in keys:
        path = _trip_path(out, k, cfg_id)
        try:
            rows.append(_read_trip(path, k, cfg_id))
        except _BadTrip as bad:
            raise RuntimeError(f"trip file {path} failed its checks ({bad})") from None
    df = pd.DataFrame(rows)
    from analysis.metrics import comfort_classes

    if len(df):
        df["class"] = comfort_classes(df.rel_max_movement, df.late_rate)
    return df


def write_tables(
    out: Path,
    df: pd.DataFrame,
    cfg: EnvConfig,
    controllers,
    settings,
    seeds,
    identity: dict[str, Any] | None = None,
) -> None:
    from analysis.stats import controller_summary
    from envs.gym.env import package_versions

    identity = identity if identity is not None else config_identity(cfg)
    cfg_id = _id_of(identity)
    atomic_write_parquet(out / "results.parquet", df)
    atomic_write_text(out / "results.csv", df.to_csv(index=False))
    summary = controller_summary(df)
    atomic_write_text(out / "summary.csv", summary.to_csv(index=False))
    manifest = {
        "controllers": controllers,
        "settings": settings,
        "seeds": [int(s) for s in seeds],
        "env_config": cfg.model_dump(mode="json"),
        "config_id": cfg_id,
        "versions": package_versions(),
        "written_unix_s": time.time(),
        "trips": len(df),
        # what the config id covers besides env_config: the files it names and the version
        "config_files": identity["files"],
        "config_id_version": identity["sleepcruise"],
        "trip_format_version": TRIP_FORMAT_VERSION,
        "trips_dir": f"trips/{cfg_id}",
        "records_dir": f"records/{cfg_id}",
    }
    atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=1))


def load_results(out_dir: str | Path) -> pd.DataFrame:
    path = Path(out_dir) / "results.parquet"
    if not path.is_file():
        raise FileNotFoundError(
            f"no results in {out_dir} (expected results.parquet): run `sleepcruise evaluate` first"
        )
    return pd.read_parquet(path)


__all__ = [
    "OutputFolderBusy",
    "TripFileWarning",
    "TripKey",
    "canonical_spec",
    "config_id",
    "config_identity",
    "load_record",
    "load_results",
    "output_lock",
    "record_stem",
    "run_comparison",
    "run_trip",
]
