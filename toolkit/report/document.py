"""``sleepcruise report``: every results table of some bundles as Markdown, every figure,
one self-contained HTML page, and the README's results blocks.

:func:`sections` is the single source: each bundle gives an ordered list of
:class:`Section` (a key ``<bundle>/<table>``, a heading, a caption and a Markdown table);
:func:`write_report` writes them (``<out>/<bundle>/<table>.md``, ``report.md``, figures,
``report.html``); :func:`readme_blocks` / :func:`update_readme` / :func:`readme_drift` put
the same Markdown between ``<!-- report:KEY -->`` and ``<!-- /report -->`` markers in the
README, so a README number cannot drift from its data (tests/test_report.py).
"""

from __future__ import annotations

import base64
import html
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from analysis.stats import DEFAULT_N_BOOT
from envs.io import atomic_write_text
from toolkit.report import tables
from toolkit.report.bundle import Bundle


@dataclass(frozen=True)
class Section:
    """One table of the report: ``key`` (``<bundle>/<table>``), heading, caption, Markdown."""

    key: str
    heading: str
    caption: str
    table: str


def _timing_table(bundle: Bundle, n_boot: int = 0) -> pd.DataFrame:
    timing = bundle.manifest.get("timing") or {}
    if not timing:
        return pd.DataFrame()
    parts = timing.get("parts_wall_s") or {}
    n_sittings = len(timing.get("sittings") or [None])
    rows = [{"part": "total" + (f" ({n_sittings} sittings)" if n_sittings > 1 else ""),
             "wall time (min)": tables.nan_to_dash(
                 float(timing.get("total_wall_s", float("nan"))) / 60)}]
    rows += [{"part": part, "wall time (min)": tables.nan_to_dash(sec / 60)}
             for part, sec in sorted(parts.items(), key=lambda kv: -kv[1]) if sec >= 3.0]
    aliases = bundle.manifest.get("aliases") or {}  # driven once, under their source's label
    per = {c: s for c, s in (timing.get("trip_seconds_per_controller") or {}).items()
           if c not in aliases}
    rows += [{"part": f"trips of `{c}` (CPU, summed)", "wall time (min)":
              tables.nan_to_dash(sec / 60)}
             for c, sec in sorted(per.items(), key=lambda kv: -kv[1])[:8]]
    return pd.DataFrame(rows)


def _claims_table(bundle: Bundle, n_boot: int) -> pd.DataFrame:
    """The paper's claims (:func:`analysis.claims.evaluate_claims`, which raises ``n_boot`` to
    what its Holm correction needs), one row per component."""
    from analysis.claims import evaluate_claims

    table = evaluate_claims(bundle.trips, n_boot=n_boot)
    return table[table["metric"].notna()]


def _holm_p(r: object) -> str:
    from analysis.stats import format_p

    p = format_p(r.p_holm, bound=bool(r.p_holm_bound))  # type: ignore[attr-defined]
    if r.expect == "≈":  # type: ignore[attr-defined]
        p += f"; equivalence {format_p(r.p_equiv_holm, bound=bool(r.p_equiv_holm_bound))}"  # type: ignore[attr-defined]
    return p


def _claims_detail(bundle: Bundle, n_boot: int = DEFAULT_N_BOOT) -> pd.DataFrame:
    """One row per component: the claim and its verdict, which agents (the labels pooled) or
    baselines it tests, the paired difference with its interval and the Holm-adjusted p (a
    bound where a p at the resampling floor makes it one: "≤ …",
    :func:`analysis.stats.format_p`)."""
    rows = [{
        "claim": r.claim, "tests": str(r.group).split(" (")[0], "verdict": r.verdict,
        "component": f"{r.metric}: `{r.a}` {r.expect} `{r.b}`",
        "difference [95 % CI]": tables.ci_text(r.diff, r.lo, r.hi, 3),
        "Holm p": _holm_p(r), "outcome": r.outcome,
    } for r in _claims_table(bundle, n_boot).itertuples()]
    return pd.DataFrame(rows)


def _claims(bundle: Bundle, n_boot: int = DEFAULT_N_BOOT) -> pd.DataFrame:
    """One row per claim: its verdict, which agents or baselines it tests, and each
    component's paired difference, Holm p and outcome in one cell."""
    rows = []
    for (claim, group), g in _claims_table(bundle, n_boot).groupby(["claim", "group"],
                                                                   sort=False):
        evidence = "; ".join(
            f"{r.metric} `{r.a}` − `{r.b}` {r.diff:+.2f} [{r.lo:+.2f}, {r.hi:+.2f}], "
            f"p {_holm_p(r)} ({r.outcome})" for r in g.itertuples())
        rows.append({"claim": claim, "tests": str(group).split(" (")[0],
                     "verdict": g["verdict"].iloc[0], "evidence (paired, Holm p)": evidence})
    return pd.DataFrame(rows)


def _budget_spec(bundle: Bundle) -> dict | None:
    """The budget stage's verdict entry of a bundle's manifest (None for other bundles)."""
    spec = bundle.manifest.get("budget")
    return spec if isinstance(spec, dict) and "roles" in spec else None


def _budget_rows(bundle: Bundle, n_boot: int = DEFAULT_N_BOOT) -> pd.DataFrame:
    """The equal-budget verdict's rows (:func:`analysis.budget_verdict.row_table`):
    every controller pooled over its training seeds, with its role; empty for a bundle the
    budget stage did not write."""
    spec = _budget_spec(bundle)
    if spec is None:
        return pd.DataFrame()
    from analysis import budget_verdict

    roles = dict(spec["roles"])  # the manifest's keys are sorted: the table's order is kept
    roles = {label: roles[label] for label in spec.get("order", roles)}
    t = budget_verdict.row_table(bundle.trips, roles, spec.get("oracle"))
    return pd.DataFrame([{
        "controller": f"`{r.controller}`", "role": r.role,
        "seeds": int(r.n_training_seeds),
        "trips": budget_verdict.distinct_trips(r.n_trips, r.n_training_seeds),
        "episode return (paper) [95 % CI]": tables.ci_text(
            r.accumulated_reward_mean, r.accumulated_reward_lo, r.accumulated_reward_hi),
        "late rate, whole route [95 % CI]": tables.ci_text(
            r.late_rate_route_mean, r.late_rate_route_lo, r.late_rate_route_hi),
        "wake-up rate [95 % CI]": tables.ci_text(r.wake_rate, r.wake_rate_lo, r.wake_rate_hi),
        "regret vs bound [95 % CI]": tables.ci_text(
            r.reward_regret, r.reward_regret_lo, r.reward_regret_hi),
    } for r in t.itertuples()])


def _param_text(params: Sequence[tuple[str, Any]]) -> str:
    """``name value`` pairs, 3 significant digits: a winner's parameters in one cell."""
    return ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in params)


def _budget_tuning(bundle: Bundle, n_boot: int = DEFAULT_N_BOOT) -> pd.DataFrame:
    """One row per tuned family: its budget, the CPU h its study spent, its trials and its
    winner on the validation split (empty for a bundle without the stage's study records)."""
    spec = _budget_spec(bundle)
    families = (spec or {}).get("families")
    if not isinstance(families, list):
        return pd.DataFrame()
    rows = []
    for fam in families:
        trials = fam.get("trials", {})
        counts = ", ".join(f"{n} {state.lower()}" for state, n in sorted(trials.items()))
        win = fam.get("winner")
        rows.append({
            "family": f"`{fam['family']}`", "budget (CPU h)": f"{fam['budget_cpu_h']:g}",
            "spent (CPU h)": f"{fam['spent_cpu_h']:.3f}",
            "trials": f"{sum(trials.values())} ({counts})",
            "winner": "—" if win is None else
            "the defaults" if win["default"] else f"trial {win['trial']}",
            "validation return": "—" if win is None else f"{win['value']:.3f}",
            "winner's parameters": "—" if win is None or win["default"] else
            _param_text(win["params"])})
    return pd.DataFrame(rows)


def _budget_pairs(bundle: Bundle, n_boot: int = DEFAULT_N_BOOT) -> pd.DataFrame:
    """One row per RL-vs-MPC pair (:func:`analysis.budget_verdict.pair_tests`): its
    verdict (the return's) and each test's paired difference, Holm p and outcome."""
    spec = _budget_spec(bundle)
    if spec is None:
        return pd.DataFrame()
    from analysis import budget_verdict
    from analysis.stats import format_p

    tests = budget_verdict.pair_tests(
        bundle.trips, budget_verdict.verdict_pairs(list(spec["rl"]), list(spec["mpc"])),
        n_boot=n_boot)
    names = {metric: short for metric, _, short in budget_verdict.PAIR_TESTS}
    rows = []
    for (a, b), g in tests.groupby(["a", "b"], sort=False):
        row = {"RL vs MPC": f"`{a}` vs `{b}`", "verdict": g["verdict"].iloc[0]}
        for r in g.itertuples():
            row[f"{names[r.metric]} (RL − MPC)"] = (
                f"{tables.ci_text(r.diff, r.lo, r.hi, 3)}, Holm p "
                f"{format_p(r.p_holm, bound=bool(r.p_holm_bound))} ({r.outcome})")
        rows.append(row)
    return pd.DataFrame(rows)


#: (table name, heading, caption maker, table maker), in the report's order.
_TABLES: tuple[tuple[str, str, Callable[[Bundle], str],
                    Callable[[Bundle, int], pd.DataFrame]], ...]
_TABLES = (
    ("main", "Every controller, the paper's objective",
     lambda b: f"{b.trips.groupby(['setting', 'seed']).ngroups} trips of the `test` split on "
               f"{b.map_label}; agents pooled over their training seeds (intervals: setting × "
               "trip seed × training seed cluster bootstrap; others setting × trip seed); "
               "regret against the bound of the paper's return",
     lambda b, n: tables.main_table(b.trips, "paper", n_boot=n)),
    ("main-whole_route", "Every controller, the whole-route objective",
     lambda b: "the same trips scored by the whole-route objective (every wake-up costs "
               f"λ = {tables.DEFAULT_WAKE_PENALTY:g} wherever it happens); regret against "
               "the bound of that objective",
     lambda b, n: tables.main_table(b.trips, "whole_route", n_boot=n)),
    ("seeds", "Each training seed of each agent",
     lambda b: "the per-seed values behind the pooled rows", lambda b, n: tables.per_seed_table(
         b.trips)),
    ("claims", "The paper's claims",
     lambda b: "paired tests on shared trips, decided at Holm-adjusted α = 0.05",
     _claims),
    ("claims-detail", "The paper's claims, component by component",
     lambda b: "every component's paired difference, Holm p and outcome", _claims_detail),
    ("verdicts", "RL against the MPCs and the best fixed level, under both objectives",
     lambda b: "paired difference of the objective's return on the same trips; Holm over "
               "each objective's pairs",
     lambda b, n: tables.verdict_summary(b.trips, n_boot=n)),
    ("bounds", "The clairvoyant bound under each objective",
     lambda b: "each bound searched for its own objective; the paper's return lets a "
               "wake-up in the last section cost nothing",
     lambda b, n: tables.bounds_table(b.trips)),
    ("penalty", "The whole-route objective's price of a wake-up",
     lambda b: "mean whole-route return per controller at each λ", lambda b, n: tables.
     penalty_table(b.trips)),
    ("timing", "Where the run's wall time went", lambda b: str(b.manifest.get("command", "")),
     _timing_table),
    ("budget", "The equal-budget comparison: every tuned family and RL over MPC",
     lambda b: str((_budget_spec(b) or {}).get("caption", "")), _budget_rows),
    ("budget-tuning", "Each family's tuning at equal budget",
     lambda b: "every trial scored on the validation split (mean episode return); the "
               "study's CPU h include PPO's training; a winner that is the defaults keeps the "
               "family's untuned parameters", _budget_tuning),
    ("budget-pairs", "RL against MPC at equal budget",
     lambda b: "paired on the same trips, RL − MPC; Holm over every pair's three tests; the "
               "verdict is the return's", _budget_pairs),
)

#: The table names of a bundle's report, in order.
TABLE_NAMES: tuple[str, ...] = tuple(t[0] for t in _TABLES)


#: The tables of an equal-budget bundle's report (its rows are not the main table's: the
#: paper's claims and the main table's verdicts would test controllers it does not hold).
BUDGET_TABLE_NAMES: tuple[str, ...] = ("budget", "budget-tuning", "budget-pairs", "seeds")


def default_tables(bundle: Bundle) -> tuple[str, ...]:
    """The tables a report of ``bundle`` holds: :data:`BUDGET_TABLE_NAMES` for the budget
    stage's bundle, every other table for the others."""
    if _budget_spec(bundle) is not None:
        return BUDGET_TABLE_NAMES
    return tuple(n for n in TABLE_NAMES if n not in BUDGET_TABLE_NAMES or n == "seeds")


def sections(bundle: Bundle, names: Sequence[str] | None = None,
             n_boot: int = DEFAULT_N_BOOT) -> list[Section]:
    """The report's tables for ``bundle`` (``names``: which, in that order; default
    :func:`default_tables`; ``n_boot``: the bootstrap resamples, the README's tables use the
    default), empty ones left out (e.g. no per-seed table without agents trained over
    seeds)."""
    out = []
    by_name = {t[0]: t for t in _TABLES}
    for name in default_tables(bundle) if names is None else names:
        if name not in by_name:
            raise ValueError(f"report table {name!r}: unknown; allowed: {', '.join(TABLE_NAMES)}")
        _, heading, caption, make = by_name[name]
        df = make(bundle, n_boot)
        if len(df):
            out.append(Section(f"{bundle.name}/{name}", f"{heading} — {bundle.title}",
                               caption(bundle), tables.markdown(df)))
    return out


def figures(bundle: Bundle, out: Path, n_boot: int = DEFAULT_N_BOOT) -> list[Path]:
    """The bundle's figures into ``out`` (PNG and PDF): regret against the bound under each
    objective present, late rate and wake-up rate per controller (Figs. 5, 6), movement vs
    late rate (Fig. 4)."""
    from analysis import figures as fig
    from analysis.labels import pool_training_seeds
    from analysis.stats import controller_summary

    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for objective in tables.OBJECTIVES:
        regret = tables.regret_frame(bundle.trips, objective, n_boot=n_boot)
        if regret is not None:
            paths += fig.fig_regret(regret, out / f"fig_regret_{objective}")
    pooled = pool_training_seeds(bundle.trips)
    pooled = pooled[~pooled["controller"].isin(list(tables.BOUND_LABELS.values())[1:])]
    summary = controller_summary(pooled, n_boot=n_boot)
    paths += fig.fig_late_rate(summary, out / "fig5_late_rate")
    paths += fig.fig_wakeup_rate(summary, out / "fig6_wakeup_rate")
    paths += fig.fig_cloud(pooled, out / "fig4_cloud")
    return paths


def _md_table_to_html(table: str) -> str:
    lines = [ln for ln in table.splitlines() if ln.strip()]

    def cells(line: str) -> list[str]:
        parts = re.split(r"(?<!\\)\|", line.strip())[1:-1]
        return [html.escape(p.strip().replace("\\|", "|")) for p in parts]

    def code(text: str) -> str:
        return re.sub(r"`([^`]*)`", r"<code>\1</code>", text)

    head = "".join(f"<th>{code(c)}</th>" for c in cells(lines[0]))
    body = "".join("<tr>" + "".join(f"<td>{code(c)}</td>" for c in cells(ln)) + "</tr>"
                   for ln in lines[2:])
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


_CSS = ("body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}"
        "table{border-collapse:collapse;margin:.5em 0 1.5em;font-size:13px}"
        "th,td{border:1px solid #ccc;padding:3px 6px;text-align:left}th{background:#f3f3f3}"
        "img{max-width:100%;border:1px solid #eee}figure{margin:1em 0}"
        "p.caption{color:#555;font-size:13px}")


def html_page(secs: Sequence[Section], figures_png: Sequence[Path], title: str) -> str:
    """One self-contained HTML page (no network): the tables, then the figures inlined as
    base64 PNG."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
             f"</title><style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>"]
    for s in secs:
        parts.append(f"<h2 id='{html.escape(s.key)}'>{html.escape(s.heading)}</h2>"
                     f"<p class='caption'>{html.escape(s.caption)}</p>"
                     f"{_md_table_to_html(s.table)}")
    for png in figures_png:
        data = base64.b64encode(Path(png).read_bytes()).decode()
        parts.append(f"<figure><img alt='{html.escape(png.stem)}' "
                     f"src='data:image/png;base64,{data}'><figcaption>{html.escape(png.stem)}"
                     "</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts)


def report_markdown(secs: Sequence[Section]) -> str:
    """All sections as one Markdown document."""
    return "\n\n".join(f"## {s.heading}\n\n*{s.caption}*\n\n{s.table}" for s in secs) + "\n"


def write_report(bundles: Sequence[Bundle], out: Path, *, with_figures: bool = True,
                 n_boot: int = DEFAULT_N_BOOT) -> list[Path]:
    """Write every table (``<out>/<bundle>/<table>.md``), ``<out>/report.md``, the figures
    (``<out>/<bundle>/figures/``) and ``<out>/report.html``; the files written."""
    out = Path(out)
    written: list[Path] = []
    all_secs: list[Section] = []
    pngs: list[Path] = []
    for b in bundles:
        secs = sections(b, n_boot=n_boot)
        all_secs += secs
        for s in secs:
            path = out / f"{s.key}.md"
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(path, f"{s.table}\n")
            written.append(path)
        if with_figures:
            made = figures(b, out / b.name / "figures", n_boot)
            written += made
            pngs += [p for p in made if p.suffix == ".png"]
    atomic_write_text(out / "report.md", report_markdown(all_secs))
    atomic_write_text(out / "report.html", html_page(all_secs, pngs, "sleepcruise results"))
    return [*written, out / "report.md", out / "report.html"]


#: ``<!-- report:KEY -->``, the table (possibly empty, never another marker), ``<!-- /report -->``
_BLOCK = re.compile(r"<!-- report:(?P<key>[\w./-]+) -->\n(?P<body>(?:(?!<!-- /?report).)*?)\n?"
                    r"<!-- /report -->", re.S)


def readme_blocks(bundles: Sequence[Bundle], n_boot: int = DEFAULT_N_BOOT) -> dict[str, str]:
    """Key → the Markdown table :func:`sections` makes, for every table of ``bundles``."""
    return {s.key: s.table for b in bundles for s in sections(b, n_boot=n_boot)}


def _keys_in(text: str) -> list[str]:
    return [m.group("key") for m in _BLOCK.finditer(text)]


def update_readme(path: Path, bundles: Sequence[Bundle],
                  blocks: dict[str, str] | None = None) -> list[str]:
    """Rewrite every ``<!-- report:KEY -->`` block of the file ``path`` with the table
    ``KEY`` (ValueError naming a key no bundle makes); the keys rewritten."""
    text = Path(path).read_text()
    blocks = readme_blocks(bundles) if blocks is None else blocks
    unknown = [k for k in _keys_in(text) if k not in blocks]
    if unknown:
        raise ValueError(f"{path}: report block(s) {unknown} name no table of the bundles "
                         f"(tables: {sorted(blocks)})")
    new = _BLOCK.sub(lambda m: f"<!-- report:{m.group('key')} -->\n{blocks[m.group('key')]}\n"
                               "<!-- /report -->", text)
    atomic_write_text(path, new)
    return _keys_in(new)


def readme_drift(path: Path, bundles: Sequence[Bundle],
                 blocks: dict[str, str] | None = None) -> dict[str, tuple[str, str]]:
    """Key → (README's block, the report's table) for every block of ``path`` that differs
    from what :func:`readme_blocks` makes (empty: the README matches its data); ``blocks``:
    :func:`readme_blocks` of ``bundles`` if already made."""
    text = Path(path).read_text()
    blocks = readme_blocks(bundles) if blocks is None else blocks
    return {m.group("key"): (m.group("body"), blocks.get(m.group("key"), "<no such table>"))
            for m in _BLOCK.finditer(text)
            if blocks.get(m.group("key")) != m.group("body")}
