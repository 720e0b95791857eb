"""Paper Fig. 3: train (or reuse) PPO agents per network and seed, read their reward logs
and judge convergence with :mod:`analysis.convergence`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from analysis import convergence as cv
from analysis import figures
from envs.io import atomic_write_text
from toolkit.repro import training
from toolkit.repro.options import Fig3Options

FIG3_LABELS = {"lstm": "LSTM", "transformer": "Transformer"}


#: The paper's claim (§V-B): "Both models converge within 500 iterations".
PAPER_CONVERGENCE_ITERATIONS = 500


def train_agents(opts: Fig3Options) -> dict[str, list[Path]]:
    """Train (or, with ``reuse``, reuse finished and continue unfinished) every (policy,
    seed) run of Fig. 3; the run folders per policy."""
    seeds, iterations, _ = opts.resolved()
    t = training.ppo_train()
    runs: dict[str, list[Path]] = {}
    for policy in opts.policies:
        runs[policy] = []
        for seed in range(seeds):
            run = training.run_dir(opts.out, policy, seed)
            final = run / t.MODEL_DIR / t.MODEL_JSON
            if run.exists() and not opts.reuse:
                raise SystemExit(
                    f"{run} exists: pass --reuse to reuse or continue it, or choose another --out"
                )
            if (
                opts.reuse
                and final.is_file()
                and json.loads(final.read_text()).get("iterations") == iterations
            ):
                print(f"reuse {policy} seed {seed}: {run}")
            else:
                print(f"train {policy} seed {seed} ({iterations} iterations) -> {run}", flush=True)
                training.train_agent(policy, run, iterations=iterations, seed=seed,
                            resume=opts.reuse and (run / t.TRAIN_JSON).is_file(), opts=opts)
            runs[policy].append(run)
    return runs


def reward_curves(runs: dict[str, list[Path]], iterations: int) -> dict[str, np.ndarray]:
    """policy → (seeds, iterations) accumulated episode reward, from each run's reward log."""
    csv = training.ppo_train().REWARDS_CSV
    return {
        p: np.vstack([cv.reward_curve(pd.read_csv(r / csv), iterations) for r in rs])
        for p, rs in runs.items()
    }


def fig3(opts: Fig3Options) -> dict[str, Any]:
    """Paper Fig. 3: train/reuse the agents, judge convergence, draw and save the figure.

    Writes ``<out>/fig3_convergence.png/.pdf`` and ``<out>/fig3_convergence.json`` (the
    definition, set-up, per-policy convergence and run folders); returns that JSON's dict.
    """
    seeds, iterations, window = opts.resolved()
    runs = train_agents(opts)
    curves = reward_curves(runs, iterations)
    per_policy = cv.convergence_summary(curves, window, PAPER_CONVERGENCE_ITERATIONS)
    for policy, row in per_policy.items():
        row["runs"] = [str(r) for r in runs[policy]]
    result: dict[str, Any] = {
        "definition": cv.definition(window),
        "iterations": iterations,
        "seeds": seeds,
        "window": window,
        "setting": opts.setting,
        "data_regime": opts.data_regime,
        "quick": opts.quick,
        "paper_claim_iterations": PAPER_CONVERGENCE_ITERATIONS,
        "policies": per_policy,
    }
    conv = {p: r["convergence_iteration_mean_curve"] for p, r in per_policy.items()}
    out = Path(opts.out)
    figs = figures.fig_convergence(curves, conv, window, out / "fig3_convergence", FIG3_LABELS)
    result["figures"] = [str(f) for f in figs]
    atomic_write_text(out / "fig3_convergence.json", json.dumps(result, indent=2))
    print_convergence(result)
    return result


def print_convergence(result: dict[str, Any]) -> None:
    """The Fig. 3 result in a few lines: convergence per policy and the figure paths."""
    print(f"convergence ({result['definition']}):")
    for policy, r in result["policies"].items():
        print(
            f"  {FIG3_LABELS.get(policy, policy):12s} "
            f"mean curve: {r['convergence_iteration_mean_curve']}"
            f"  per seed: {r['convergence_iteration_per_seed']}"
            f"  (first reached: {r['reach_iteration_mean_curve']})"
            f"  reward {r['initial_reward']:.3f} -> plateau {r['plateau_reward']:.3f}"
        )
    print("figures:", ", ".join(result["figures"]))
