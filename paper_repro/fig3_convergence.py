"""Paper Fig. 3: convergence of PPO training — accumulated reward vs iteration, LSTM and
Transformer (paper §V-B: "Both models converge within 500 iterations").

Trains each network over several seeds (paper set-up, §V-A: 2000 iterations × 20 steps, Adam
1e-4, γ = 0.99, one model per traffic setting, a pool of 100 trips), reads each run's
``rewards.csv`` (one row per iteration), and plots the running mean of the accumulated
episode reward, mean over seeds with a 95 % band (Student-t over seeds, clipped at 0 as
rewards are non-negative; with 2 seeds it is wide: t₀.₉₇₅,₁ = 12.7), to
``<out>/fig3_convergence.png`` and ``.pdf`` (one 3.5 in column). Results go to
``<out>/fig3_convergence.json``; the runs live in ``<out>/fig3_runs/<policy>/seed<k>/``.

Convergence (stated, as the paper does not define it): let m(t) be the trailing running
mean (window W iterations, NaN-aware: iterations in which no episode ended are skipped) of
the accumulated reward, and P the mean of m over the last 10 % of iterations (the plateau).
The convergence iteration is the first t after which |m(t′) − P| ≤ 0.05·|P| for every
t′ ≥ t; if the last iteration is outside the band, the run did not converge (None). It is
computed on each seed's curve and on the mean-over-seeds curve. Also reported: the *reach*
iteration, the first t with |m(t) − P| ≤ 0.05·|P| (the curve may leave the band again).

Usage::

    python paper_repro/fig3_convergence.py --quick --out /tmp/fig3     # ~1 min smoke run
    python paper_repro/fig3_convergence.py --seeds 3            # the paper's schedule
    python paper_repro/fig3_convergence.py --reuse              # re-plot / continue
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.stats import t as student_t

from analysis.figures import PALETTE, _figure, _save
from controllers.ppo.train import MODEL_DIR, MODEL_JSON, REWARDS_CSV, TRAIN_JSON, train
from envs.io import atomic_write_text

POLICIES = ("lstm", "transformer")
LABELS = {"lstm": "LSTM", "transformer": "Transformer"}
#: the paper's claim (§V-B)
PAPER_CONVERGENCE_ITERATIONS = 500
TOLERANCE = 0.05
TAIL = 0.10


def running_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over ``window`` samples, ignoring NaN (NaN where the window has none)."""
    if window < 1:
        raise ValueError(f"window = {window}: must be >= 1")
    x = np.asarray(x, dtype=float)
    ok = np.isfinite(x)
    s = np.cumsum(np.where(ok, x, 0.0))
    c = np.cumsum(ok)
    s_lag = np.r_[np.zeros(window), s[:-window]] if len(x) > window else np.zeros_like(s)
    c_lag = np.r_[np.zeros(window), c[:-window]] if len(x) > window else np.zeros_like(s)
    n = c - c_lag
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (s - s_lag) / np.maximum(n, 1), np.nan)


def _band(
    curve: np.ndarray, window: int, tol: float, tail: float
) -> tuple[np.ndarray, float, float] | None:
    """(running mean m, plateau P, band half-width) of a curve; None if it has no data."""
    m = running_mean(curve, window)
    if not np.isfinite(m).any():
        return None
    k = max(1, math.ceil(tail * len(m)))
    plateau = float(np.nanmean(m[-k:]))
    band = tol * abs(plateau)
    if band == 0.0:
        band = tol * float(np.nanmax(m) - np.nanmin(m))
    return m, plateau, band


def convergence_iteration(
    curve: np.ndarray, window: int = 1, tol: float = TOLERANCE, tail: float = TAIL
) -> int | None:
    """First iteration (1-based) after which the running mean stays within ``tol``·|P| of the
    plateau P (mean of the running mean over the last ``tail`` of the run); None if the last
    iteration is outside the band. A zero plateau uses ``tol`` × the curve's range instead."""
    b = _band(curve, window, tol, tail)
    if b is None:
        return None
    m, plateau, band = b
    idx = np.flatnonzero(~(np.abs(m - plateau) <= band))  # NaN counts as outside
    if idx.size == 0:
        return 1
    if idx[-1] == len(m) - 1:
        return None
    return int(idx[-1]) + 2


def reach_iteration(
    curve: np.ndarray, window: int = 1, tol: float = TOLERANCE, tail: float = TAIL
) -> int | None:
    """First iteration (1-based) at which the running mean enters the band of
    :func:`convergence_iteration` (it may leave it again: noise); None if never."""
    b = _band(curve, window, tol, tail)
    if b is None:
        return None
    m, plateau, band = b
    idx = np.flatnonzero(np.abs(m - plateau) <= band)
    return int(idx[0]) + 1 if idx.size else None


def reward_curve(run_dir: Path, iterations: int) -> np.ndarray:
    """Accumulated episode reward per iteration 1..iterations (NaN: no episode ended)."""
    df = pd.read_csv(run_dir / REWARDS_CSV)
    s = df.set_index("iteration")["ep_reward_mean"].astype(float)
    return s.reindex(range(1, iterations + 1)).to_numpy()


def mean_band(curves: np.ndarray, level: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds (rows) and a two-sided Student-t interval of the mean, per iteration."""
    n = np.sum(np.isfinite(curves), axis=0)
    mean = np.nanmean(curves, axis=0) if curves.size else np.array([])
    with np.errstate(invalid="ignore"):
        sd = np.nanstd(curves, axis=0, ddof=1)
        half = np.where(
            n >= 2,
            student_t.ppf(0.5 + level / 2, np.maximum(n - 1, 1)) * sd / np.sqrt(np.maximum(n, 1)),
            np.nan,
        )
    return mean, mean - half, mean + half


def run_all(
    out: Path,
    policies: Sequence[str],
    seeds: int,
    iterations: int,
    reuse: bool,
    train_kwargs: dict[str, Any],
) -> dict[str, list[Path]]:
    """Train (or reuse) every (policy, seed) run; returns the run dirs per policy."""
    runs: dict[str, list[Path]] = {}
    for policy in policies:
        runs[policy] = []
        for seed in range(seeds):
            run = out / "fig3_runs" / policy / f"seed{seed}"
            final = run / MODEL_DIR / MODEL_JSON
            if run.exists() and not reuse:
                raise SystemExit(
                    f"{run} exists: pass --reuse to reuse or continue it, or choose another --out"
                )
            if (
                reuse
                and final.is_file()
                and json.loads(final.read_text()).get("iterations") == iterations
            ):
                print(f"reuse {policy} seed {seed}: {run}")
            else:
                print(f"train {policy} seed {seed} ({iterations} iterations) -> {run}", flush=True)
                train(
                    policy,
                    run,
                    iterations=iterations,
                    seed=seed,
                    resume=reuse and (run / TRAIN_JSON).is_file(),
                    **train_kwargs,
                )
            runs[policy].append(run)
    return runs


def plot(
    curves: dict[str, np.ndarray], conv: dict[str, int | None], window: int, out_stem: Path
) -> list[Path]:
    """Fig. 3: running-mean accumulated reward vs iteration, mean ± 95 % band over seeds."""
    with _figure(2.2) as (fig, (ax,)):
        for i, (policy, c) in enumerate(curves.items()):
            color = PALETTE[i % len(PALETTE)]
            sm = np.vstack([running_mean(row, window) for row in c])
            mean, lo, hi = mean_band(sm)
            lo = np.maximum(lo, 0.0)  # R(ε) >= 0, so the accumulated reward is too
            x = np.arange(1, sm.shape[1] + 1)
            it = conv[policy]
            label = f"{LABELS.get(policy, policy)} (n={len(c)}, conv. {it if it else '—'})"
            ax.plot(x, mean, color=color, label=label)
            ax.fill_between(x, lo, hi, color=color, alpha=0.25, lw=0)
            if it:
                ax.axvline(it, color=color, ls=":", lw=0.8)
        ax.set_xlabel("training iteration")
        ax.set_ylabel(f"accumulated reward\n(running mean, {window} it.)")
        ax.set_xlim(1, max(len(next(iter(curves.values()))[0]), 2))
        ax.legend(loc="lower right")
        return _save(fig, out_stem)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description="Paper Fig. 3: PPO convergence (LSTM, Transformer)")
    ap.add_argument(
        "--quick", action="store_true", help="smoke run: 30 iterations, 2 seeds, 1.5 km routes"
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=Path("results/paper"),
        help="output directory (default results/paper, as the other figures)",
    )
    ap.add_argument("--seeds", type=int, default=None, help="seeds per network (default 3)")
    ap.add_argument("--iterations", type=int, default=None, help="iterations (default 2000)")
    ap.add_argument(
        "--reuse", action="store_true", help="reuse finished runs on disk; continue unfinished ones"
    )
    ap.add_argument("--setting", type=int, default=0, help="traffic setting index (default 0)")
    ap.add_argument("--data-regime", choices=("pool", "fresh"), default="pool")
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--n-steps", type=int, default=20)
    ap.add_argument(
        "--window",
        type=int,
        default=None,
        help="running-mean window in iterations (default max(5, iterations/20))",
    )
    ap.add_argument("--policies", default=",".join(POLICIES))
    args = ap.parse_args(argv)

    seeds = args.seeds if args.seeds is not None else (2 if args.quick else 3)
    iterations = args.iterations if args.iterations is not None else (30 if args.quick else 2000)
    if seeds < 1 or iterations < 1:
        ap.error("--seeds and --iterations must be >= 1")
    window = args.window or max(5, iterations // 20)
    env_config = {"route": {"length_m": 1500.0}} if args.quick else None
    policies = tuple(args.policies.split(","))
    train_kwargs = {
        "n_steps": args.n_steps,
        "setting": args.setting,
        "lr": args.lr,
        "data_regime": args.data_regime,
        "env_config": env_config,
        "progress": not args.quick,
        "checkpoint_every": max(1, iterations // 10),
    }
    out: Path = args.out
    runs = run_all(out, policies, seeds, iterations, args.reuse, train_kwargs)

    curves = {p: np.vstack([reward_curve(r, iterations) for r in rs]) for p, rs in runs.items()}
    result: dict[str, Any] = {
        "definition": (
            f"first iteration after which the trailing running mean (window "
            f"{window}) stays within {TOLERANCE:.0%} of its plateau (mean over the "
            f"last {TAIL:.0%} of iterations); None = not converged"
        ),
        "iterations": iterations,
        "seeds": seeds,
        "window": window,
        "setting": args.setting,
        "data_regime": args.data_regime,
        "quick": args.quick,
        "paper_claim_iterations": PAPER_CONVERGENCE_ITERATIONS,
        "policies": {},
    }
    conv: dict[str, int | None] = {}
    for policy, c in curves.items():
        per_seed = [convergence_iteration(row, window) for row in c]
        mean_curve = np.nanmean(c, axis=0)
        conv[policy] = convergence_iteration(mean_curve, window)
        sm = running_mean(mean_curve, window)
        k = max(1, math.ceil(TAIL * iterations))
        result["policies"][policy] = {
            "convergence_iteration_mean_curve": conv[policy],
            "convergence_iteration_per_seed": per_seed,
            "reach_iteration_mean_curve": reach_iteration(mean_curve, window),
            "reach_iteration_per_seed": [reach_iteration(row, window) for row in c],
            "plateau_reward": float(np.nanmean(sm[-k:])),
            "initial_reward": float(np.nanmean(c[:, :window])),
            "within_paper_claim": conv[policy] is not None
            and conv[policy] <= PAPER_CONVERGENCE_ITERATIONS,
            "runs": [str(r) for r in runs[policy]],
        }
    figs = plot(curves, conv, window, out / "fig3_convergence")
    result["figures"] = [str(f) for f in figs]
    atomic_write_text(out / "fig3_convergence.json", json.dumps(result, indent=2))
    print(f"convergence ({result['definition']}):")
    for policy, r in result["policies"].items():
        print(
            f"  {LABELS.get(policy, policy):12s} "
            f"mean curve: {r['convergence_iteration_mean_curve']}"
            f"  per seed: {r['convergence_iteration_per_seed']}"
            f"  (first reached: {r['reach_iteration_mean_curve']})"
            f"  reward {r['initial_reward']:.3f} -> plateau {r['plateau_reward']:.3f}"
        )
    print("figures:", ", ".join(result["figures"]))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
