"""Where and at what scale the reproduction runs: :class:`ReproOptions`, Fig. 3's
:class:`Fig3Options`, the maps it drives, :func:`scale` (the trips, the env) and the
equal-budget stage's :class:`BudgetScale` (:func:`budget_scale`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from envs.map_kinds import map_kind as map_kind_row

#: Fig. 3: the networks trained.
FIG3_POLICIES = ("lstm", "transformer")
#: The map kinds the reproduction drives (rows of :data:`envs.map_kinds.MAP_KINDS`, which give
#: their labels and results-folder suffixes): CARLA's Town07, as the paper did (shipped
#: package data, envs/data/town07), and the generated Town07-like map family, kept for
#: generalisation; not ``file`` (a map file of one's own is no reproduction).
REPRO_MAP_KINDS: tuple[str, ...] = ("carla-town07", "town07")
#: The map the reproduction drives by default; every printed table names the map it ran on.
REPRO_MAP = "carla-town07"
#: Training seeds of every learned controller at the paper's scale: a learned result moves
#: with its training seed (Fig. 3), so each agent is trained three times (seeds 0, 1, 2).
AGENT_SEEDS = 3
#: The families the equal-budget stage (``sleepcruise repro budget``) tunes, each with the
#: same CPU-hour budget, in the verdict table's order.
BUDGET_FAMILIES: tuple[str, ...] = ("ppo-lstm", "ppo-transformer", "mpc-osqp", "mpc-casadi",
                                    "actn")
#: The budget stage's default CPU hours per family: the quick scale's (a few trials each),
#: the paper scale's (≈ 15 PPO trials at the paper's schedule; pass ``--budget-cpu-h``).
BUDGET_CPU_H_QUICK = 0.003
BUDGET_CPU_H_FULL = 2.0
#: Training seeds (0, 1, 2) of every learned row of the budget stage, at both scales.
BUDGET_SEEDS = 3


@dataclass(frozen=True)
class ReproOptions:
    """Where and at what scale the reproduction runs.

    out: results and figures folder (a ``quick``/``full`` subfolder is used, the map kind's
    ``results_suffix`` appended: ``-generated`` on the generated maps); quick: the small CI
    scale instead of the paper's;
    map_kind: the map (:data:`REPRO_MAP_KINDS`, default CARLA Town07); workers: parallel trip
    processes;
    extra_controllers: controller specs joined to the comparison; protocols: the agent
    protocols (:func:`~toolkit.repro.protocols.protocol_agents`) whose agents are trained
    (or reused) and evaluated.
    """

    out: Path = Path("results/paper")
    quick: bool = False
    workers: int = 2
    map_kind: str = REPRO_MAP
    extra_controllers: tuple[str, ...] = ()
    #: agent protocols trained and evaluated (:data:`~toolkit.repro.protocols.PROTOCOLS`);
    #: () leaves them out
    protocols: tuple[str, ...] = ("generalisation",)
    #: PPO iterations of the protocol agents; None: Fig. 3's (quick 30, else 2000)
    agent_iterations: int | None = None
    #: networks trained per protocol
    agent_policies: tuple[str, ...] = FIG3_POLICIES
    #: training seeds of every agent in the comparison (Fig. 3's agents and the protocols'
    #: agents), each its own row (:func:`~toolkit.repro.lineup.seed_label`); None: the
    #: scale's default (:data:`AGENT_SEEDS`, quick 1)
    agent_seeds: int | None = None
    #: join the clairvoyant bound (:data:`~toolkit.repro.lineup.ORACLE_SPEC`) to the
    #: comparison, for the regrets
    oracle: bool = True
    #: train the generalisation agents even where a shipped agent of the paper's scale exists
    #: (:func:`~toolkit.repro.training.reuse_shipped_agents`)
    retrain: bool = False
    #: the budget stage's CPU hours per family (:func:`check_budget_cpu_h`); None: the
    #: scale's (:data:`BUDGET_CPU_H_QUICK`, :data:`BUDGET_CPU_H_FULL`)
    budget_cpu_h: float | None = None

    def __post_init__(self) -> None:
        check_map(self.map_kind)
        if self.agent_seeds is not None and self.agent_seeds < 1:
            raise ValueError(f"agent_seeds = {self.agent_seeds}: allowed >= 1")
        if self.budget_cpu_h is not None:
            check_budget_cpu_h(self.budget_cpu_h)

    @property
    def budget(self) -> BudgetScale:
        """The budget stage's set-up at this scale (:func:`budget_scale`), with this run's
        budget."""
        return budget_scale(self.quick, self.budget_cpu_h)

    @property
    def n_agent_seeds(self) -> int:
        """Training seeds per agent (:attr:`agent_seeds`, else 1 quick, :data:`AGENT_SEEDS`)."""
        if self.agent_seeds is not None:
            return self.agent_seeds
        return 1 if self.quick else AGENT_SEEDS

    @property
    def results_dir(self) -> Path:
        """``<out>/quick`` or ``<out>/full`` (``…-generated`` on the generated maps): results,
        records, Fig. 3 runs."""
        return Path(self.out) / (("quick" if self.quick else "full")
                                 + map_kind_row(self.map_kind).results_suffix)

    def fig3_options(self, **fields: Any) -> Fig3Options:
        """Fig. 3's set-up at this scale and on this map (``fields``: further options)."""
        return Fig3Options(quick=self.quick, map_kind=self.map_kind, **fields)

    def figure_stem(self, name: str) -> Path:
        """``<results_dir>/figures/<name>`` (folder created)."""
        d = self.results_dir / "figures"
        d.mkdir(parents=True, exist_ok=True)
        return d / name


def check_map(map_kind: str) -> str:
    """``map_kind`` if the reproduction drives it (:data:`REPRO_MAP_KINDS`); else ValueError."""
    if map_kind not in REPRO_MAP_KINDS:
        raise ValueError(f"map = {map_kind!r}: allowed {list(REPRO_MAP_KINDS)} ({maps_help()})")
    return map_kind


def map_name(map_kind: str) -> str:
    """What the reproduction's tables call ``map_kind`` (its label in envs.map_kinds)."""
    return map_kind_row(check_map(map_kind)).label


def maps_help() -> str:
    """``name: help; …`` of the maps the reproduction drives, for help texts."""
    return "; ".join(f"{k.name}: {k.help}" for k in map(map_kind_row, REPRO_MAP_KINDS))


def results_folders_help() -> str:
    """The results subfolders of the maps with a suffix, for help texts: ``quick-generated/
    or full-generated/ with --map town07``."""
    return "; ".join(f"quick{k.results_suffix}/ or full{k.results_suffix}/ with --map {k.name}"
                     for k in map(map_kind_row, REPRO_MAP_KINDS) if k.results_suffix)


def scale(quick: bool, map_kind: str = REPRO_MAP) -> dict[str, Any]:
    """Quick: a small run for CI. Default: the paper's scale (>= 100 trips per controller).

    Results are on the protocol's held-out ``test`` split (quick: its first 2 settings × 3
    seeds); ``tune``: the ``train`` trips the constant baseline is tuned on (quick: 2 × 2);
    ``env``: the env config overrides (the map; quick: 1.5 km routes).
    """
    from toolkit.protocol import get_split

    test, train = get_split("test"), get_split("train")
    env: dict[str, Any] = {"map": {"kind": check_map(map_kind)}}
    if quick:
        return {
            "settings": list(test.settings[:2]),
            "seeds": list(test.seeds[:3]),
            "env": {**env, "route": {"length_m": 1500.0}},
            "cloud_trips": 6,
            "tune": train.subset(2, 2),
        }
    return {"settings": list(test.settings), "seeds": list(test.seeds), "env": env,
            "cloud_trips": 10, "tune": train}


@dataclass(frozen=True)
class Fig3Options:
    """Fig. 3's training set-up (paper §V-A: 2000 iterations × 20 steps, Adam 1e-4, one
    model per traffic setting, a pool of trips). ``None`` fields take the scale's default:
    seeds 3 (quick 2), iterations 2000 (quick 30), window max(5, iterations / 20)."""

    out: Path = Path("results/paper")
    quick: bool = False
    seeds: int | None = None
    iterations: int | None = None
    reuse: bool = False
    setting: int = 0
    data_regime: str = "pool"
    lr: float = 1e-4
    n_steps: int = 20
    window: int | None = None
    policies: tuple[str, ...] = FIG3_POLICIES
    map_kind: str = REPRO_MAP

    def resolved(self) -> tuple[int, int, int]:
        """(seeds, iterations, window); ValueError if seeds or iterations < 1."""
        seeds = self.seeds if self.seeds is not None else (2 if self.quick else 3)
        iterations = self.iterations if self.iterations is not None else (
            30 if self.quick else 2000)
        if seeds < 1 or iterations < 1:
            raise ValueError("--seeds and --iterations must be >= 1")
        from analysis.convergence import default_window

        return seeds, iterations, self.window or default_window(iterations)


def check_budget_cpu_h(value: object) -> float:
    """``value`` as CPU hours per family if it is a finite number > 0; else ValueError of
    one line naming ``--budget-cpu-h``, the value and what is allowed."""
    ok = (isinstance(value, (int, float)) and not isinstance(value, bool)
          and math.isfinite(float(value)) and float(value) > 0)
    if not ok:
        raise ValueError(f"--budget-cpu-h = {value!r}: allowed a finite number of CPU hours "
                         f"> 0 per family (default: {BUDGET_CPU_H_QUICK:g} with --quick, "
                         f"{BUDGET_CPU_H_FULL:g} at the paper's scale)")
    return float(value)


@dataclass(frozen=True)
class BudgetScale:
    """The equal-budget stage's set-up (``sleepcruise repro budget``, docs/tuning.md).

    budget_cpu_h: every family's tuning budget (CPU hours, PPO's training included);
    trials: the studies' trial cap, far above what the budget allows (the budget binds);
    validation_trips: the seeded subset of the validation split trials are scored on (None:
    all 20); ppo_options / ppo_space: the PPO families' ``--option`` / ``--space`` entries
    (the paper's schedule at full scale); seeds: training seeds of every learned row
    (:data:`BUDGET_SEEDS`); over_mpc_iterations / over_mpc_n_steps: the schedule of the LSTM
    over the tuned MPC (the paper's 2000 × 20 at full scale); families:
    :data:`BUDGET_FAMILIES`; seed: the studies' seed (sampler, subset, PPO's trial runs).
    """

    budget_cpu_h: float
    trials: int
    validation_trips: int | None
    ppo_options: tuple[tuple[str, int], ...]
    ppo_space: tuple[str, ...]
    seeds: int
    over_mpc_iterations: int
    over_mpc_n_steps: int
    families: tuple[str, ...] = BUDGET_FAMILIES
    seed: int = 0

    def __post_init__(self) -> None:
        check_budget_cpu_h(self.budget_cpu_h)
        if self.seeds < BUDGET_SEEDS:
            raise ValueError(f"seeds = {self.seeds}: allowed >= {BUDGET_SEEDS} (a learned "
                             "result moves with its training seed)")
        unknown = [f for f in self.families if f not in BUDGET_FAMILIES]
        if unknown or not self.families:
            raise ValueError(f"families = {list(self.families)}: allowed a non-empty subset "
                             f"of {list(BUDGET_FAMILIES)}")

    def as_dict(self) -> dict[str, Any]:
        """The set-up as plain JSON values (for the stage's manifest)."""
        from dataclasses import asdict

        out = asdict(self)
        out["ppo_options"] = dict(self.ppo_options)
        out["ppo_space"] = list(self.ppo_space)
        out["families"] = list(self.families)
        return out


def budget_scale(quick: bool, budget_cpu_h: float | None = None) -> BudgetScale:
    """The budget stage at the quick scale (a tiny budget, 1 validation trip, PPO trials of
    4 iterations × 10 sections, the LSTM over the MPC 2 iterations × 5 sections) or the
    paper's (the whole validation split, the paper's schedule); ``budget_cpu_h`` replaces
    the scale's budget."""
    budget = check_budget_cpu_h(budget_cpu_h) if budget_cpu_h is not None else (
        BUDGET_CPU_H_QUICK if quick else BUDGET_CPU_H_FULL)
    if quick:
        return BudgetScale(budget_cpu_h=budget, trials=1000, validation_trips=1,
                           ppo_options=(("iterations", 4), ("eval_every", 4), ("n_steps", 10)),
                           ppo_space=("batch_size=5,10",), seeds=BUDGET_SEEDS,
                           over_mpc_iterations=2, over_mpc_n_steps=5)
    return BudgetScale(budget_cpu_h=budget, trials=1000, validation_trips=None,
                       ppo_options=(), ppo_space=(), seeds=BUDGET_SEEDS,
                       over_mpc_iterations=2000, over_mpc_n_steps=20)
