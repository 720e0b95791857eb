"""The agent protocols (:data:`PROTOCOLS`): which agents train on which trips and are
tested on which, trained (or reused) and evaluated beside the baselines."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from envs.io import atomic_write_text
from toolkit.repro import lineup, options, training
from toolkit.repro.options import ReproOptions

#: The agent protocols: name → label tag pattern (``{k}``: the paper protocol's setting).
PROTOCOLS = {"generalisation": "gen", "paper": "s{k}"}


#: Settings the paper protocol trains on (one model per network and setting).
PAPER_N_SETTINGS = 3


#: Trips in the paper protocol's per-setting pool (paper: 100).
PAPER_POOL_SIZE = 100


def paper_settings(n: int = PAPER_N_SETTINGS) -> list[int]:
    """``n`` settings of the ``train`` split for the paper protocol, chosen greedily (in the
    split's order) to cover distinct roughness classes and density bands first."""
    from toolkit.protocol import get_split, setting_stratum

    train = list(get_split("train").settings)
    chosen: list[int] = []
    for strict in (True, False):
        for k in train:
            if len(chosen) >= n or k in chosen:
                continue
            klass, band = setting_stratum(k)
            seen = [setting_stratum(c) for c in chosen]
            if not strict or all(klass != c and band != b for c, b in seen):
                chosen.append(k)
    return chosen


@dataclass(frozen=True)
class ProtocolAgent:
    """One agent of a protocol: what it trains on, what it is tested on, where it lives."""

    protocol: str
    policy: str
    label: str
    run: Path
    overrides: dict[str, Any]
    train_settings: tuple[int, ...]
    test_settings: tuple[int, ...]
    test_seeds: tuple[int, ...]
    #: the agent's training seed (its row label carries it, :func:`lineup.seed_label`)
    seed: int = 0

    @property
    def spec(self) -> str:
        """The labelled controller spec, ``<label>=ppo-<policy>:<run>``."""
        return f"{self.label}=ppo-{self.policy}:{self.run}"

    def train_trips(self) -> set[tuple[int, int]]:
        """Every (setting, trip seed) of the agent's training pool."""
        from controllers.ppo.config import make_train_config

        seeds = make_train_config(self.policy, data_regime="pool",
                                  **{k: v for k, v in self.overrides.items()
                                     if k in ("seeds", "pool_size", "pool_seed")}).pool_seeds()
        return {(int(k), int(s)) for k in self.train_settings for s in seeds}


def protocol_agents(protocol: str, results: Path, quick: bool = False,
                    policies: Sequence[str] = options.FIG3_POLICIES,
                    seeds: int = 1) -> list[ProtocolAgent]:
    """The agents of ``protocol`` (:data:`PROTOCOLS`) and their train/test trips, each
    network trained with seeds ``0 .. seeds - 1`` (one agent per seed).

    ``generalisation``: per network, one model on the pool ``train`` settings × ``train``
    seeds (one pair per episode), tested on the scale's ``test`` trips (settings it never
    saw). ``paper``: per network and :func:`paper_settings` setting (quick: 2), one model on
    a pool of :data:`PAPER_POOL_SIZE` trip seeds (the test seeds excluded), tested on the
    scale's ``test`` seeds of that setting. Run folders: ``<results>/protocols/<protocol>/``
    (generalisation: ``<policy>/seed<k>``, one population per network; paper:
    ``setting<k>/<policy>``, seed 0 only).
    """
    from controllers.ppo.data import trip_pool
    from toolkit.protocol import get_split

    if protocol not in PROTOCOLS:
        raise SystemExit(f"protocol {protocol!r}: unknown; available: {list(PROTOCOLS)}")
    scaled = options.scale(quick)
    test_settings, test_seeds = tuple(scaled["settings"]), tuple(int(s) for s in scaled["seeds"])
    root = Path(results) / "protocols" / protocol
    agents: list[ProtocolAgent] = []
    if protocol == "generalisation":
        train = get_split("train")
        for policy in policies:
            label = f"{lineup.AGENT_POLICIES.get(policy, policy.upper())}-{PROTOCOLS[protocol]}"
            overrides = {"setting": None, "settings": tuple(train.settings),
                         "seeds": tuple(train.seeds), "data_regime": "pool"}
            for seed in range(seeds):
                agents.append(ProtocolAgent(protocol, policy, lineup.seed_label(label, seed),
                                            root / policy / f"seed{seed}", overrides,
                                            tuple(train.settings), test_settings, test_seeds,
                                            seed))
        return agents
    all_test = tuple(get_split("test").seeds)
    seeds = tuple(int(s) for s in trip_pool(PAPER_POOL_SIZE, 0, exclude=all_test))
    for k in paper_settings(2 if quick else PAPER_N_SETTINGS):
        for policy in policies:
            tag = PROTOCOLS[protocol].format(k=k)
            label = f"{lineup.AGENT_POLICIES.get(policy, policy.upper())}-{tag}"
            overrides = {"setting": k, "settings": None, "seeds": seeds, "data_regime": "pool"}
            agents.append(ProtocolAgent(protocol, policy, label, root / f"setting{k}" / policy,
                                        overrides, (k,), (k,), test_seeds))
    return agents


def agent_seeds(opts: ReproOptions, protocol: str) -> int:
    """Training seeds per network of ``protocol``: the run's (:attr:`ReproOptions.n_agent_seeds`)
    for ``generalisation`` (it joins the main table), 1 for ``paper`` (its own table: 3
    settings × 2 networks already)."""
    return opts.n_agent_seeds if protocol == "generalisation" else 1


def ensure_protocol_agents(opts: ReproOptions, protocol: str) -> list[ProtocolAgent]:
    """Train (or reuse, or continue) every agent of ``protocol`` through
    :func:`~toolkit.repro.training.train_agent`; the agents."""
    iterations = opts.agent_iterations or opts.fig3_options().resolved()[1]
    fig3_opts = opts.fig3_options()
    agents = protocol_agents(protocol, opts.results_dir, opts.quick, opts.agent_policies,
                             agent_seeds(opts, protocol))
    for a in agents:
        if not training.model_json(a.run).is_file() or json.loads(
                training.model_json(a.run).read_text()).get("iterations") != iterations:
            print(f"train {a.label} ({iterations} iterations) -> {a.run}", flush=True)
            training.train_agent(a.policy, a.run, iterations=iterations, seed=a.seed,
                                 resume=True, opts=fig3_opts, **a.overrides)
    return agents


def ensure_protocol_results(opts: ReproOptions, protocol: str) -> pd.DataFrame:
    """Run (or resume) ``protocol``'s agents with the paper's baselines and the tuned constant
    baseline on the protocol's test trips (one runner call per test-settings group, into
    ``<results_dir>/protocol_<protocol>/``); the table, with a ``protocol`` column, also
    written to ``<results_dir>/protocol_<protocol>.csv``."""
    from toolkit.runner import run_comparison

    agents = ensure_protocol_agents(opts, protocol)
    baselines = [*lineup.PAPER_BASELINES, lineup.best_fixed_spec(opts)]
    groups: dict[tuple[tuple[int, ...], tuple[int, ...]], list[str]] = {}
    for a in agents:
        groups.setdefault((a.test_settings, a.test_seeds), []).append(a.spec)
    frames = []
    for (sets, seeds), specs in groups.items():
        driven, aliases = lineup.drive_once(baselines + specs)  # BestFixed2 = actn:2: once
        df = run_comparison(driven, list(sets), list(seeds),
                            opts.results_dir / f"protocol_{protocol}",
                            env_config=options.scale(opts.quick, opts.map_kind)["env"],
                            workers=opts.workers, progress=True)
        frames.append(lineup.with_aliases(df, baselines + specs, aliases))
    df = pd.concat(frames, ignore_index=True).assign(protocol=protocol)
    atomic_write_text(opts.results_dir / f"protocol_{protocol}.csv", df.to_csv(index=False))
    return df
