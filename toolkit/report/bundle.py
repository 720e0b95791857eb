"""Results bundles: a run's per-trip table and manifest, compact enough to ship in the repo.

A bundle is a folder (``results/bundles/<name>/``) with

* ``trips.csv.gz`` — the per-trip table of every controller of the run (the runner's
  ``results.parquet`` rows, one per controller × trip; no per-tick records), the run folders'
  absolute paths in the ``spec`` column replaced by ``<run>`` so the file does not depend on
  where the run was made; gzip with a zero timestamp, so the same table gives the same bytes;
* ``manifest.json`` — :data:`BUNDLE_FORMAT`, the bundle's name and title, the map, the
  command that made the run, its timing (``timing.json``), the tuned constant baseline's
  train-split table, and per run folder the runner's manifest (controllers, settings, seeds,
  env config, config id, package versions).

:func:`export_bundle` writes one from run folders (atomically: a half-written bundle is never
left behind); :func:`load_bundle` reads one back and refuses a malformed one with a message
naming the file and what is wrong. :data:`BUNDLE_BUDGET_BYTES` is the size budget of all
bundles together (checked by a test).
"""

from __future__ import annotations

import gzip
import io
import json
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from envs.io import atomic_write_bytes, atomic_write_text

#: Version of the bundle layout (bumped when a file or field changes meaning).
BUNDLE_FORMAT = 1
TRIPS_FILE = "trips.csv.gz"
MANIFEST_FILE = "manifest.json"
#: Where the shipped bundles live, relative to the repository root.
SHIPPED_ROOT = Path("results") / "bundles"
#: All shipped bundles together stay under this many bytes (5 MB).
BUNDLE_BUDGET_BYTES = 5_000_000
#: Columns a bundle's trip table must have.
REQUIRED_COLUMNS = ("controller", "setting", "seed", "late_rate", "woke", "accumulated_reward")
#: What replaces a run folder's absolute path in the ``spec`` column.
RUN_PLACEHOLDER = "<run>"


class BundleError(ValueError):
    """A bundle that cannot be read: the message names the file and what is wrong."""


@dataclass(frozen=True)
class Bundle:
    """One loaded bundle: its folder, per-trip table and manifest."""

    path: Path
    trips: pd.DataFrame
    manifest: dict[str, Any]

    @property
    def name(self) -> str:
        """The bundle's name (its manifest's ``name``)."""
        return str(self.manifest["name"])

    @property
    def title(self) -> str:
        """A one-line description for headings."""
        return str(self.manifest.get("title") or self.name)

    @property
    def map_label(self) -> str:
        """The map the run drove, as the tables name it."""
        return str(self.manifest.get("map_label") or self.manifest.get("map_kind", "?"))


def _gzip_csv(df: pd.DataFrame) -> bytes:
    buf = io.BytesIO()
    with gzip.GzipFile(fileobj=buf, mode="wb", mtime=0, compresslevel=9) as gz:
        gz.write(df.to_csv(index=False).encode())
    return buf.getvalue()


def _relative_specs(df: pd.DataFrame, roots: Sequence[Path]) -> pd.DataFrame:
    if "spec" not in df.columns:
        return df
    spec = df["spec"].astype(str)
    for root in sorted({str(Path(r).resolve()) for r in roots}, key=len, reverse=True):
        spec = spec.str.replace(root, RUN_PLACEHOLDER, regex=False)
    return df.assign(spec=spec)


def _relative_json(value: Any, roots: Sequence[Path]) -> Any:
    """``value`` (a run's manifest) with every string's absolute run paths replaced by
    :data:`RUN_PLACEHOLDER`, as :func:`_relative_specs` does for the trip table."""
    if isinstance(value, dict):
        return {k: _relative_json(v, roots) for k, v in value.items()}
    if isinstance(value, list):
        return [_relative_json(v, roots) for v in value]
    if isinstance(value, str):
        for root in sorted({str(Path(r).resolve()) for r in roots}, key=len, reverse=True):
            value = value.replace(root, RUN_PLACEHOLDER)
    return value


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return value if isinstance(value, dict) else None


def is_bundle(folder: Path | str) -> bool:
    """Whether ``folder`` holds a bundle's two files (not a runner output folder)."""
    return (Path(folder) / TRIPS_FILE).is_file() and (Path(folder) / MANIFEST_FILE).is_file()


def shipped_bundle(name: str) -> Path | None:
    """The shipped bundle ``name`` (:data:`SHIPPED_ROOT` under the working folder, else under
    the repository this package was installed from); None where neither has it."""
    here = Path(__file__).resolve().parents[2]
    for root in (Path.cwd(), here):
        folder = root / SHIPPED_ROOT / name
        if is_bundle(folder):
            return folder
    return None


def run_table(folder: Path) -> pd.DataFrame:
    """The per-trip table of one runner output folder (``results.parquet``) or of a bundle
    (its trips, without their ``run`` column: the bundle is then one run of the new one);
    BundleError naming the folder if it has neither."""
    path = Path(folder) / "results.parquet"
    if path.is_file():
        return pd.read_parquet(path)
    if is_bundle(folder):
        return load_bundle(folder).trips.drop(columns="run", errors="ignore")
    raise BundleError(f"{folder}: no results.parquet (run the comparison first)")


def _run_manifest(folder: Path) -> dict[str, Any]:
    """What a bundle records of one of its runs: the runner's manifest, or for a run that is
    itself a bundle, its name, title, command and its runs' manifests."""
    manifest = _read_json(Path(folder) / "manifest.json") or {}
    if not is_bundle(folder):
        return manifest
    return {"bundle": manifest.get("name"), "title": manifest.get("title"),
            "command": manifest.get("command"), "runs": manifest.get("runs", {})}


def _with_aliases(trips: pd.DataFrame, aliases: dict[str, str]) -> pd.DataFrame:
    """``trips`` with each alias's rows (its source's, relabelled) right after the source's;
    BundleError for an alias whose source is missing or whose label is taken."""
    if not aliases:
        return trips
    labels = list(dict.fromkeys(trips["controller"]))
    missing = sorted(src for src in aliases.values() if src not in labels)
    taken = sorted(a for a in aliases if a in labels)
    if missing or taken:
        raise BundleError(f"aliases: source controller(s) {missing} not in the runs, label(s) "
                          f"{taken} already there; an alias names a driven controller and a "
                          "new label")
    frames = []
    for label in labels:
        rows = trips[trips["controller"] == label]
        frames.append(rows)
        frames += [rows.assign(controller=a) for a, src in aliases.items() if src == label]
    return pd.concat(frames, ignore_index=True)


def export_bundle(
    out: Path,
    runs: Mapping[str, Path],
    *,
    name: str,
    title: str,
    map_kind: str,
    map_label: str,
    command: str,
    results_dir: Path | None = None,
    drop_controllers: Sequence[str] = (),
    select: Mapping[str, Mapping[str, str]] | None = None,
    aliases: Mapping[str, str] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write the bundle ``out`` from the runner output folders ``runs`` (role → folder, e.g.
    ``{"main": …, "bound-whole_route": …}``, or a bundle's folder, whose trips are then one
    run; their tables are concatenated, a controller label appearing in two runs is
    refused). ``results_dir``: the reproduction's results folder, for
    its ``timing.json`` and ``tune_fixed.csv`` (optional); ``drop_controllers``: labels left
    out; ``select``: per run role, the controllers taken from that run and their labels in
    the bundle (old → new; the others of that run are left out), for a run made by another
    command under other labels (recorded in the manifest); ``aliases``: label → the label of
    a controller driven once for both (the reproduction's ``aliases.json``: the tuned
    constant baseline when its level is a paper baseline's), whose rows the alias gets under
    its own label, right after them (recorded in the manifest); ``extra``: further manifest
    entries a command's report tables read (the budget stage's ``budget``), never one of the
    bundle's own keys. Replaces ``out`` whole, atomically (written beside it, then renamed)."""
    frames = []
    run_manifests: dict[str, Any] = {}
    select = dict(select or {})
    for role, folder in runs.items():
        df = run_table(folder)
        if role in select:
            missing = sorted(set(select[role]) - set(df["controller"]))
            if missing:
                raise BundleError(f"{folder}: no controller(s) {missing} to select")
            df = df[df["controller"].isin(list(select[role]))]
            df = df.assign(controller=df["controller"].map(dict(select[role])))
        frames.append(df.assign(run=role))
        run_manifests[role] = _run_manifest(Path(folder))
    trips = pd.concat(frames, ignore_index=True)
    trips = trips[~trips["controller"].isin(list(drop_controllers))]
    trips = _with_aliases(trips, dict(aliases or {}))
    per_run = trips.groupby("controller")["run"].nunique()
    if (per_run > 1).any():
        raise BundleError(f"controller(s) {sorted(per_run[per_run > 1].index)} appear in more "
                          "than one run: label them apart")
    roots = [Path(f) for f in runs.values()] + ([Path(results_dir)] if results_dir else [])
    trips = _relative_specs(trips, roots).reset_index(drop=True)
    run_manifests = _relative_json(run_manifests, roots)
    manifest: dict[str, Any] = {
        "bundle_format": BUNDLE_FORMAT, "name": name, "title": title, "map_kind": map_kind,
        "map_label": map_label, "command": command, "trips": len(trips),
        "controllers": list(dict.fromkeys(trips["controller"])), "runs": run_manifests,
        "selected": {role: dict(m) for role, m in select.items()},
        "aliases": dict(aliases or {}),
    }
    clash = sorted(set(extra or {}) & set(manifest))
    if clash:
        raise BundleError(f"extra: key(s) {clash} are the bundle's own; use other names")
    manifest.update(dict(extra or {}))
    if results_dir is not None:
        timing = _read_json(Path(results_dir) / "timing.json")
        if timing is not None:
            manifest["timing"] = timing
        tune = Path(results_dir) / "tune_fixed.csv"
        if tune.is_file():
            manifest["tune_fixed"] = pd.read_csv(tune).to_dict(orient="records")
    out = Path(out)
    staging = out.with_name(f".{out.name}.partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    atomic_write_bytes(staging / TRIPS_FILE, _gzip_csv(trips))
    atomic_write_text(staging / MANIFEST_FILE, json.dumps(manifest, indent=1, sort_keys=True,
                                                          default=str) + "\n")
    if out.exists():
        shutil.rmtree(out)
    staging.rename(out)
    return out


def load_bundle(path: Path | str) -> Bundle:
    """The bundle in folder ``path``; BundleError naming the file and the fault when a file
    is missing or unreadable, the format is another, or a required column is missing."""
    folder = Path(path)
    if not folder.is_dir():
        raise BundleError(f"bundle {folder}: no such folder (a bundle is a folder with "
                          f"{TRIPS_FILE} and {MANIFEST_FILE}; shipped ones: {SHIPPED_ROOT}/)")
    manifest = _read_json(folder / MANIFEST_FILE)
    if manifest is None:
        raise BundleError(f"bundle {folder}: {MANIFEST_FILE} missing or not a JSON object")
    fmt = manifest.get("bundle_format")
    if fmt != BUNDLE_FORMAT:
        raise BundleError(f"bundle {folder}: bundle_format = {fmt!r}; this version reads "
                          f"{BUNDLE_FORMAT}")
    if not isinstance(manifest.get("name"), str) or not manifest["name"]:
        raise BundleError(f"bundle {folder}: {MANIFEST_FILE} has no name")
    try:
        trips = pd.read_csv(folder / TRIPS_FILE, compression="gzip")
    except (OSError, ValueError, EOFError) as err:
        raise BundleError(f"bundle {folder}: {TRIPS_FILE} unreadable ({err})") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in trips.columns]
    if missing:
        raise BundleError(f"bundle {folder}: {TRIPS_FILE} lacks column(s) {missing}")
    return Bundle(folder, trips, manifest)


def bundles_size_bytes(root: Path | str = SHIPPED_ROOT) -> int:
    """Bytes of every file under ``root`` (the shipped bundles)."""
    return sum(p.stat().st_size for p in Path(root).rglob("*") if p.is_file())
