"""The comfort shield study (``sleepcruise shield``): every controller with and without the
shield on the same held-out trips, the trade-off of the fixed levels with and without it, and
the controllers that predict the wrist against an infant they did not model.

Data flow: the specs (:func:`study_controllers`) → :func:`toolkit.runner.run_comparison` on
the ``test`` split (resumable, one folder per env config) → paired differences
shield − without per controller (:func:`shield_effects`, the two-way cluster bootstrap of
:func:`analysis.stats.paired_comparison`) → ``shield_table.md``/``.csv`` and
``fig_shield_tradeoff.png``; then the same model-using controllers on the same trips with
the wrist mismatched (``faults.wrist_param_spread``), paired against the nominal run
(:func:`mismatch_effects`) → ``mismatch_table.md``/``.csv``.

A shielded row is labelled ``<label>+shield``; the robust shield (``robust=true``: the bound
over 8 corner wrist models, docs/model.md#comfort-shield) ``<label>+robust``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.stats import holm, paired_comparison
from envs.io import atomic_write_text
from toolkit.protocol import get_split

#: the controllers of the study: (label, spec) of the unshielded controller. ``BestFixed`` is
#: ``Actn3`` (the level with the best mean return on the ``train`` split,
#: :func:`toolkit.protocol.tune_fixed_level`): the runner drives a spec once, so it is that row
BASE_CONTROLLERS: tuple[tuple[str, str], ...] = (
    *((f"Actn{k}", f"actn:{k}") for k in range(11)),
    ("rand", "rand"),
    ("LSTM", "ppo-lstm:paper"),
    ("TF", "ppo-transformer:paper"),
    ("LSTM-gen", "ppo-lstm:gen"),
    ("TF-gen", "ppo-transformer:gen"),
    ("mpc-osqp", "mpc-osqp:level=5"),
    ("mpc-casadi", "mpc-casadi:level=5"),
)
#: the controllers that predict the wrist, driven again with the wrist mismatched
MODEL_USERS: tuple[tuple[str, str], ...] = (
    ("mpc-osqp", "mpc-osqp:level=5"),
    ("mpc-casadi", "mpc-casadi:level=5"),
    ("Actn5+shield", "shield(actn:5)"),
    ("Actn8+shield", "shield(actn:8)"),
    ("Actn5+robust", "shield(actn:5):robust=true"),
    ("Actn8+robust", "shield(actn:8):robust=true"),
)
#: the rows a pool of agents is compared with
POOL_AGAINST: tuple[str, ...] = ("mpc-osqp", "mpc-casadi", "mpc-osqp+shield",
                                 "mpc-casadi+shield")
#: the metrics compared, with their display names
EFFECT_METRICS: dict[str, str] = {
    "woke": "wake-up rate",
    "late_rate_route": "late rate, whole route",
    "accumulated_reward": "episode return",
    "rms_jerk_mps3": "RMS jerk (m/s³)",
}
#: the wrist mismatch of the faults study (experiments/faults_wearable.toml): each of m, k, c
#: × exp(N(0, 0.2²)) per trip
MISMATCH_SPREAD = 0.2


@dataclass(frozen=True)
class ShieldStudyOptions:
    """What the study drives: trips (default the ``test`` split), extra (label, spec) pairs
    (e.g. agents trained behind the shield), the wrist mismatch and the bootstrap."""

    out: Path
    settings: tuple[int, ...] = ()
    seeds: tuple[int, ...] = ()
    extra: tuple[tuple[str, str], ...] = ()
    #: name → labels pooled into one row (an agent's training seeds), compared with POOL_AGAINST
    pools: tuple[tuple[str, tuple[str, ...]], ...] = ()
    mismatch_spread: float = MISMATCH_SPREAD
    base: tuple[tuple[str, str], ...] = BASE_CONTROLLERS
    model_users: tuple[tuple[str, str], ...] = MODEL_USERS
    workers: int = 2
    n_boot: int = 10_000
    env: dict = field(default_factory=dict)

    def trips(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(settings, seeds): the given ones, else the ``test`` split's."""
        split = get_split("test")
        return (self.settings or tuple(split.settings), self.seeds or tuple(split.seeds))


def shielded_spec(spec: str) -> str:
    """``spec`` behind the comfort shield (default options)."""
    return f"shield({spec})"


def study_controllers(opts: ShieldStudyOptions) -> list[str]:
    """Labelled specs: every base controller with and without the shield, then the extras."""
    out: list[str] = []
    for label, spec in opts.base:
        out += [f"{label}={spec}", f"{label}+shield={shielded_spec(spec)}"]
    out += [f"{label}={spec}" for label, spec in opts.extra]
    return out


def shield_effects(results: pd.DataFrame, labels: Sequence[str], *, n_boot: int,
                   seed: int = 0) -> pd.DataFrame:
    """Per controller label L with a row ``L+shield``: the paired difference shield − without
    of every :data:`EFFECT_METRICS` (mean, interval, p), Holm-adjusted within each metric,
    and the shield's mean intervention rate and infeasible decisions per trip."""
    rows = []
    for label in labels:
        shielded = f"{label}+shield"
        g = results[results["controller"] == shielded]
        row: dict[str, object] = {
            "controller": label,
            "intervention_rate": float(np.nanmean(g["shield_intervention_rate"])),
            "infeasible_per_trip": float(np.nanmean(g["shield_infeasible"])),
        }
        for metric in EFFECT_METRICS:
            cmp = paired_comparison(results, shielded, label, metric, n_boot=n_boot, seed=seed)
            row.update({f"{metric}_without": cmp.mean_b, f"{metric}_with": cmp.mean_a,
                        f"{metric}_diff": cmp.diff, f"{metric}_lo": cmp.lo,
                        f"{metric}_hi": cmp.hi, f"{metric}_p": cmp.p, "n_pairs": cmp.n_pairs})
        rows.append(row)
    table = pd.DataFrame(rows)
    for metric in EFFECT_METRICS:
        table[f"{metric}_p_holm"] = holm(table[f"{metric}_p"].to_numpy())
    return table


def mismatch_effects(nominal: pd.DataFrame, mismatched: pd.DataFrame,
                     labels: Sequence[str], *, n_boot: int, seed: int = 0) -> pd.DataFrame:
    """Per label in both runs, in ``labels``' order: mismatched − nominal of wake-ups,
    whole-route lateness and return, paired on the same trips
    (:func:`analysis.regret.between_runs`; columns ``METRIC_nominal``/``_mismatched``)."""
    from analysis.regret import between_runs

    metrics = ("woke", "late_rate_route", "accumulated_reward")
    keep = list(labels)
    table = between_runs(nominal[nominal["controller"].isin(keep)],
                         mismatched[mismatched["controller"].isin(keep)], metrics,
                         n_boot=n_boot, seed=seed)
    table = table.rename(columns=lambda c: c.replace("_base", "_nominal")
                         .replace("_changed", "_mismatched"))
    order = {name: i for i, name in enumerate(keep)}
    return table.sort_values("controller", key=lambda c: c.map(order)).reset_index(drop=True)


def pool_seeds(results: pd.DataFrame, pools: dict[str, Sequence[str]]) -> pd.DataFrame:
    """``results`` plus one row per trip and pool: the mean over the pool's labels (an agent's
    training seeds) of each effect metric, labelled with the pool's name. A pool's interval
    then resamples trips (settings × seeds), not training seeds: the seeds' spread is shown
    per seed beside it (:func:`pooled_effects`)."""
    keys = ["setting", "seed"]
    parts = [results]
    for name, labels in pools.items():
        g = results[results["controller"].isin(list(labels))]
        missing = sorted(set(labels) - set(g["controller"]))
        if missing:
            raise ValueError(f"pool {name!r}: no trips for {missing}")
        mean = g.groupby(keys, as_index=False)[list(EFFECT_METRICS)].mean()
        parts.append(mean.assign(controller=name))
    return pd.concat(parts, ignore_index=True)


def pooled_effects(results: pd.DataFrame, pools: dict[str, Sequence[str]],
                   against: Sequence[str], *, n_boot: int, seed: int = 0) -> pd.DataFrame:
    """Each pool against each controller of ``against`` (and the pools against each other):
    pool − other of every effect metric, paired on the trips, with each pool's per-seed
    means (``seed_values``)."""
    pooled = pool_seeds(results, pools)
    names = list(pools)
    pairs = [(p, o) for p in names for o in against]
    pairs += [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    rows = []
    for a, b in pairs:
        row: dict[str, object] = {"a": a, "b": b}
        for metric in EFFECT_METRICS:
            cmp = paired_comparison(pooled, a, b, metric, n_boot=n_boot, seed=seed)
            row.update({f"{metric}_a": cmp.mean_a, f"{metric}_b": cmp.mean_b,
                        f"{metric}_diff": cmp.diff, f"{metric}_lo": cmp.lo,
                        f"{metric}_hi": cmp.hi, f"{metric}_p": cmp.p, "n_pairs": cmp.n_pairs})
        if a in pools:
            per_seed = results[results["controller"].isin(list(pools[a]))]
            means = per_seed.groupby("controller")["accumulated_reward"].mean()
            row["seed_returns_a"] = ", ".join(f"{means[c]:.2f}" for c in pools[a])
        rows.append(row)
    return pd.DataFrame(rows)


def pooled_markdown(table: pd.DataFrame) -> str:
    """The pooled comparisons as Markdown."""
    lines = ["| a | b | episode return a vs b | Δ return [95 % CI] | Δ wake-up rate | "
             "Δ late rate, whole route | a's return per training seed |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for _, r in table.iterrows():
        lines.append(
            f"| `{r['a']}` | `{r['b']}` | {r['accumulated_reward_a']:.2f} vs "
            f"{r['accumulated_reward_b']:.2f} | {_cell(r, 'accumulated_reward')} | "
            f"{_cell(r, 'woke')} | {_cell(r, 'late_rate_route')} | "
            f"{r.get('seed_returns_a', '') or ''} |")
    return "\n".join(lines) + "\n"


def _cell(row: pd.Series, metric: str, digits: int = 2) -> str:
    f = f"{{:+.{digits}f}}"
    return (f"{f.format(row[f'{metric}_diff'])} [{f.format(row[f'{metric}_lo'])}, "
            f"{f.format(row[f'{metric}_hi'])}]")


def effects_markdown(table: pd.DataFrame) -> str:
    """The with/without table as Markdown: without → with and the paired difference."""
    head = ("| controller | wake-up rate without → with | Δ wake-up rate [95 % CI] | "
            "Δ late rate, whole route | Δ episode return | Δ RMS jerk (m/s³) | "
            "interventions | infeasible per trip |")
    lines = [head, "| " + " | ".join(["---"] * 8) + " |"]
    for _, r in table.iterrows():
        lines.append(
            f"| `{r['controller']}` | {r['woke_without']:.2f} → {r['woke_with']:.2f} | "
            f"{_cell(r, 'woke')} | {_cell(r, 'late_rate_route')} | "
            f"{_cell(r, 'accumulated_reward')} | {_cell(r, 'rms_jerk_mps3')} | "
            f"{r['intervention_rate']:.1%} | {r['infeasible_per_trip']:.1f} |")
    return "\n".join(lines) + "\n"


def mismatch_markdown(table: pd.DataFrame) -> str:
    """The mismatch table as Markdown."""
    lines = ["| controller | wake-up rate nominal → mismatched | Δ wake-up rate [95 % CI] | "
             "Δ late rate, whole route | Δ episode return |", "| --- | --- | --- | --- | --- |"]
    for _, r in table.iterrows():
        lines.append(
            f"| `{r['controller']}` | {r['woke_nominal']:.2f} → {r['woke_mismatched']:.2f} | "
            f"{_cell(r, 'woke')} | {_cell(r, 'late_rate_route')} | "
            f"{_cell(r, 'accumulated_reward')} |")
    return "\n".join(lines) + "\n"


def fig_shield_tradeoff(summary: pd.DataFrame, out_stem: Path) -> list[Path]:
    """Wake-up rate against whole-route late rate of every fixed level, with and without the
    shield (two curves, levels annotated), the other controllers as points."""
    from analysis.figures import paper_style, save_figure

    with paper_style():
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.4, 4.4))
        for suffix, style, name in (("", "o-", "fixed levels"),
                                    ("+shield", "s-", "fixed levels + shield")):
            levels = [k for k in range(11) if f"Actn{k}{suffix}" in summary.index]
            rows = [summary.loc[f"Actn{k}{suffix}"] for k in levels]
            x = [r["late_rate_route_mean"] for r in rows]
            y = [r["wake_rate"] for r in rows]
            ax.plot(x, y, style, label=name, ms=4)
            for k, xi, yi in zip(levels, x, y, strict=True):
                ax.annotate(str(k), (xi, yi), textcoords="offset points", xytext=(3, 3),
                            fontsize=7)
        others = [c for c in summary.index if not c.startswith("Actn")]
        for c in others:
            r = summary.loc[c]
            ax.plot(r["late_rate_route_mean"], r["wake_rate"],
                    "^" if c.endswith("+shield") else "v", ms=5, alpha=0.8)
            ax.annotate(c, (r["late_rate_route_mean"], r["wake_rate"]), fontsize=6,
                        textcoords="offset points", xytext=(3, -6))
        ax.set_xlabel("late rate, whole route (mean over the trips)")
        ax.set_ylabel("wake-up rate (share of trips)")
        ax.set_title("The comfort shield moves the frontier: every fixed level with and without")
        ax.legend(loc="upper right", fontsize=8)
        return save_figure(fig, out_stem)


def _summary(results: pd.DataFrame, n_boot: int) -> pd.DataFrame:
    from analysis.stats import controller_summary

    return controller_summary(results, n_boot=n_boot).set_index("controller")


def run_shield_study(opts: ShieldStudyOptions) -> dict[str, Path]:
    """Run (or resume) the study; write its tables and figure into ``opts.out``."""
    from toolkit.runner import run_comparison

    settings, seeds = opts.trips()
    out = Path(opts.out)
    specs = study_controllers(opts)
    results = run_comparison(specs, list(settings), list(seeds), out / "main",
                             env_config=opts.env or None, workers=opts.workers)
    labels = [label for label, _ in opts.base]
    effects = shield_effects(results, labels, n_boot=opts.n_boot)
    summary = _summary(results, min(opts.n_boot, 2000))
    written = {
        "effects_csv": out / "shield_table.csv",
        "effects_md": out / "shield_table.md",
        "mismatch_csv": out / "mismatch_table.csv",
        "mismatch_md": out / "mismatch_table.md",
    }
    atomic_write_text(written["effects_csv"], effects.to_csv(index=False))
    atomic_write_text(written["effects_md"], effects_markdown(effects))
    fig_shield_tradeoff(summary, out / "fig_shield_tradeoff")
    atomic_write_text(out / "summary.csv", summary.reset_index().to_csv(index=False))
    env_mm = json.loads(json.dumps(opts.env or {}))
    env_mm.setdefault("faults", {})["wrist_param_spread"] = opts.mismatch_spread
    users = [f"{label}={spec}" for label, spec in opts.model_users]
    mismatched = run_comparison(users, list(settings), list(seeds), out / "mismatch",
                                env_config=env_mm, workers=opts.workers)
    nominal_users = [u for u in users if u.split("=", 1)[0] in set(results["controller"])]
    robust = [u for u in users if u not in nominal_users]
    nominal = results
    if robust:  # the robust shield's nominal trips are not in the main run: drive them
        nominal_extra = run_comparison(robust, list(settings), list(seeds), out / "robust",
                                       env_config=opts.env or None, workers=opts.workers)
        nominal = pd.concat([results, nominal_extra], ignore_index=True)
    mm = mismatch_effects(nominal, mismatched, [label for label, _ in opts.model_users],
                          n_boot=opts.n_boot)
    atomic_write_text(written["mismatch_csv"], mm.to_csv(index=False))
    atomic_write_text(written["mismatch_md"], mismatch_markdown(mm))
    written["figure"] = out / "fig_shield_tradeoff.png"
    if opts.pools:
        pools = {name: labels for name, labels in opts.pools}
        against = [c for c in POOL_AGAINST if c in set(results["controller"])]
        pooled = pooled_effects(results, pools, against, n_boot=opts.n_boot)
        written["pooled_csv"] = out / "pooled_table.csv"
        written["pooled_md"] = out / "pooled_table.md"
        atomic_write_text(written["pooled_csv"], pooled.to_csv(index=False))
        atomic_write_text(written["pooled_md"], pooled_markdown(pooled))
    return written
