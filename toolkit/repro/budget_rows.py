"""The rows of the equal-budget verdict (``sleepcruise repro budget``, docs/tuning.md) and
where their trips come from: a :class:`Row` per controller with its role; the main run's
untuned agents, driven where their weights are on disk (:func:`reference_rows`) or taken from
the main run's shipped results bundle (:func:`stored_rows`: the records of the same trips
under the same env config id, as for the clairvoyant bound); the bound otherwise driven
(:func:`bound_rows`); a tuned MPC or constant that the bundle already drove, taken from it
(:func:`stored_equivalents`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from analysis.labels import seed_label
from toolkit.repro import lineup, options, protocols, training
from toolkit.repro.options import ReproOptions

#: Row roles, in the table's order.
ROLE_RL = "tuned RL"
ROLE_OVER_MPC = "RL over the tuned MPC"
ROLE_MPC = "tuned MPC"
ROLE_FIXED = "tuned constant"
ROLE_REFERENCE = "untuned (main run)"
ROLE_BOUND = "clairvoyant bound"
ROLE_ORDER = (ROLE_RL, ROLE_OVER_MPC, ROLE_MPC, ROLE_FIXED, ROLE_REFERENCE, ROLE_BOUND)


@dataclass(frozen=True)
class Row:
    """One controller of the verdict table: its label, role, family, and its labelled specs
    (one per training seed, :func:`analysis.labels.seed_label`)."""

    label: str
    role: str
    family: str
    specs: tuple[str, ...]
    #: the results bundle whose per-trip records the row takes (its specs are then the
    #: labels of those records here, :func:`stored_rows`); "": the row is driven
    bundle: str = ""
    #: the bundle's labels of those records, where they differ from ``specs`` (a tuned row
    #: that is a controller the bundle holds under another label, :func:`stored_equivalents`)
    bundle_labels: tuple[str, ...] = ()

    @property
    def relabel(self) -> dict[str, str]:
        """The bundle's label → this row's label, for each record taken from the bundle."""
        return dict(zip(self.bundle_labels or self.specs, self.specs, strict=True))


def reference_candidates(opts: ReproOptions) -> list[tuple[str, str, list[tuple[str, Path]]]]:
    """The main run's untuned agents (Fig. 3's ``LSTM``/``TF`` and, with the generalisation
    protocol, ``LSTM-gen``/``TF-gen``, over the training seeds the main table uses), on disk
    or not: (label, family, [(labelled spec, run folder) per seed])."""
    out: list[tuple[str, str, list[tuple[str, Path]]]] = []
    for policy, label in lineup.AGENT_POLICIES.items():
        runs = [(k, training.run_dir(opts.results_dir, policy, k))
                for k in range(opts.n_agent_seeds)]
        out.append((label, f"ppo-{policy} (Fig. 3)",
                    [(f"{seed_label(label, k)}=ppo-{policy}:{run}", run) for k, run in runs]))
    if "generalisation" in opts.protocols:
        agents = protocols.protocol_agents("generalisation", opts.results_dir, opts.quick,
                                           opts.agent_policies,
                                           protocols.agent_seeds(opts, "generalisation"))
        groups: dict[str, tuple[str, list[tuple[str, Path]]]] = {}
        for a in agents:
            label = lineup.seed_of_label(a.label)[0]
            groups.setdefault(label, (f"ppo-{a.policy} (generalisation)", []))[1].append(
                (a.spec, a.run))
        out += [(label, family, members) for label, (family, members) in groups.items()]
    return out


def reference_rows(opts: ReproOptions) -> list[Row]:
    """The main run's untuned agents on disk (:func:`reference_candidates`; the seeds found),
    for reference."""
    rows: list[Row] = []
    for label, family, members in reference_candidates(opts):
        specs = tuple(spec for spec, run in members if training.model_json(run).is_file())
        if specs:
            rows.append(Row(label, ROLE_REFERENCE, family, specs))
    return rows


def main_run_bundle(opts: ReproOptions) -> Path | None:
    """The shipped results bundle of the main run on this map (``results/bundles/<map>``),
    at the paper's scale only (the quick scale's test trips are others); None without one."""
    if opts.quick:
        return None
    from toolkit.report.bundle import shipped_bundle

    return shipped_bundle(opts.map_kind)


def stored_rows(opts: ReproOptions, driven: Sequence[str] = ()) -> tuple[list[Row], pd.DataFrame]:
    """The rows the main run's shipped bundle (:func:`main_run_bundle`) gives instead of
    driving them: each untuned agent of :func:`reference_candidates` with no seed on disk
    (``driven``: the labels driven instead) over every seed the main table used, and the
    bound(s) (unless ``--no-oracle``) — their per-trip records on these same trips. Taken only
    where the bundle's run has this stage's env config id (:func:`toolkit.runner.config_id`:
    the config, the files it names, the package version) and the row's records are exactly
    this stage's test trips; otherwise the row is not taken (an agent then has no row, the
    bound is driven). The rows (``bundle`` set, specs = the bundle's labels) and their
    trips."""
    folder = main_run_bundle(opts)
    if folder is None:
        return [], pd.DataFrame()
    from controllers.registry import split_label
    from toolkit.report.bundle import load_bundle

    bundle = load_bundle(folder)
    want_id, trips = _stage_id_and_trips(opts)
    run_ids = {role: (m or {}).get("config_id") for role, m in bundle.manifest["runs"].items()}

    candidates = [(label, ROLE_REFERENCE, family, [split_label(spec)[0] for spec, _ in members])
                  for label, family, members in reference_candidates(opts)
                  if label not in driven]
    if opts.oracle:
        candidates += [(split_label(s)[0], ROLE_BOUND, "oracle", [split_label(s)[0]])
                       for s in lineup.bound_specs(opts.quick)]
    rows: list[Row] = []
    frames: list[pd.DataFrame] = []
    for label, role, family, labels in candidates:
        got = bundle.trips[bundle.trips["controller"].isin(labels)]
        why = _stored_mismatch(got, labels, trips, run_ids, want_id)
        if why:
            print(f"{label}: not taken from the bundle {folder} ({why})", flush=True)
            continue
        rows.append(Row(label, role, family, tuple(labels), bundle=str(folder)))
        frames.append(got.drop(columns="run"))
    return rows, (pd.concat(frames, ignore_index=True) if frames else pd.DataFrame())


#: the roles whose row may be a controller the main run's bundle already holds
REUSABLE_ROLES = (ROLE_MPC, ROLE_FIXED)


def stored_equivalents(opts: ReproOptions, rows: Sequence[Row]
                       ) -> tuple[list[Row], pd.DataFrame]:
    """``rows`` with each tuned MPC or constant that is a controller the main run's shipped
    bundle drove (:func:`controllers.registry.same_controller`: e.g. a winner that is the
    family's defaults, ``mpc-casadi:level=5`` with its weights spelled out) taken from it
    instead of driven again — the same checks as :func:`stored_rows` (env config id, exactly
    these test trips); such a row keeps its label, its records are the bundle's, relabelled.
    The rows (in order) and the taken trips."""
    folder = main_run_bundle(opts)
    if folder is None or not any(r.role in REUSABLE_ROLES and not r.bundle for r in rows):
        return list(rows), pd.DataFrame()
    from controllers.registry import same_controller, split_label
    from toolkit.report.bundle import load_bundle

    bundle = load_bundle(folder)
    want_id, trips = _stage_id_and_trips(opts)
    run_ids = {role: (m or {}).get("config_id") for role, m in bundle.manifest["runs"].items()}
    held = bundle.trips[["controller", "spec"]].drop_duplicates("controller")
    out: list[Row] = []
    frames: list[pd.DataFrame] = []
    for row in rows:
        match = None
        if row.role in REUSABLE_ROLES and not row.bundle and len(row.specs) == 1:
            match = next((c for c, spec in zip(held["controller"], held["spec"], strict=True)
                          if same_controller(row.specs[0], spec)), None)
        got = bundle.trips[bundle.trips["controller"] == match] if match else None
        why = "" if got is None else _stored_mismatch(got, [match], trips, run_ids, want_id)
        if got is None or why:
            if why:
                print(f"{row.label}: not taken from the bundle {folder} ({why})", flush=True)
            out.append(row)
            continue
        label = split_label(row.specs[0])[0]
        out.append(Row(row.label, row.role, row.family, (label,), bundle=str(folder),
                       bundle_labels=(match,)))
        frames.append(got.drop(columns="run").assign(controller=label))
    return out, (pd.concat(frames, ignore_index=True) if frames else pd.DataFrame())


def _stage_id_and_trips(opts: ReproOptions) -> tuple[str, set[tuple[int, int]]]:
    """This stage's env config id and its test trips (setting, seed)."""
    from envs.config import make_env_config
    from toolkit.runner import config_id

    scaled = options.scale(opts.quick, opts.map_kind)
    trips = {(int(s), int(k)) for s in scaled["settings"] for k in scaled["seeds"]}
    return config_id(make_env_config(scaled["env"])), trips


def _stored_mismatch(got: pd.DataFrame, labels: Sequence[str], trips: set[tuple[int, int]],
                     run_ids: dict[str, Any], want_id: str) -> str:
    """Why a bundle's records of ``labels`` cannot stand for driving them here ("": they
    can)."""
    missing = sorted(set(labels) - set(got["controller"]))
    if missing:
        return f"no records of {missing}"
    for role in sorted(set(got["run"])):
        if run_ids.get(role) != want_id:
            return f"its run {role!r} has config id {run_ids.get(role)!r}, this stage {want_id!r}"
    for label, g in got.groupby("controller"):
        have = {(int(s), int(k)) for s, k in zip(g["setting"], g["seed"], strict=True)}
        if len(g) != len(have) or have != trips:
            return f"{label}'s {len(g)} trips are not this stage's {len(trips)} test trips"
    return ""


def bound_rows(opts: ReproOptions) -> list[Row]:
    """The clairvoyant bound, as the main run joins it (unless ``--no-oracle``)."""
    if not opts.oracle:
        return []
    from controllers.registry import split_label

    return [Row(split_label(s)[0], ROLE_BOUND, "oracle", (s,))
            for s in lineup.bound_specs(opts.quick)]
