"""The paper's baseline claims (§V-B), checked on a results table and printed with CIs."""

from __future__ import annotations

import pandas as pd

from analysis.stats import controller_summary


def check_claims(results: pd.DataFrame) -> dict[str, bool | None]:
    """Each claim → True/False (None when a controller it needs is missing).

    Point estimates decide; the printed CIs say how firmly.
    """
    s = controller_summary(results).set_index("controller")
    have = set(s.index)
    out: dict[str, bool | None] = {}
    if {"actn:2", "actn:8", "rand"} <= have:
        wake, late = s["wake_rate"], s["late_rate_mean"]
        out["Actn8 wakes the infant most"] = bool(wake["actn:8"] >= wake.max())
        out["Actn2 is latest"] = bool(late["actn:2"] >= late.max())
        out["Rand between Actn2 and Actn8 on wake-up rate"] = bool(
            min(wake["actn:2"], wake["actn:8"])
            <= wake["rand"]
            <= max(wake["actn:2"], wake["actn:8"])
        )
        out["Rand between Actn2 and Actn8 on late rate"] = bool(
            min(late["actn:2"], late["actn:8"])
            <= late["rand"]
            <= max(late["actn:2"], late["actn:8"])
        )
    else:
        out["baseline claims"] = None
    agents = _agents(results)
    baselines = [b for b in ("actn:2", "actn:8", "rand") if b in have]
    for name in agents.values():
        for b in baselines:
            out[
                f"{name} trades off better than {b} (Pareto: no later, no more wake-ups, "
                "better on one)"
            ] = _dominates(s, name, b)
    if {"lstm", "transformer"} <= set(agents):
        lstm, tf = agents["lstm"], agents["transformer"]
        overlap = not (
            s.loc[lstm, "late_rate_hi"] < s.loc[tf, "late_rate_lo"]
            or s.loc[tf, "late_rate_hi"] < s.loc[lstm, "late_rate_lo"]
        )
        out[f"{lstm} wakes the infant less than {tf}"] = bool(
            s.loc[lstm, "wake_rate"] < s.loc[tf, "wake_rate"]
        )
        out[f"... at similar lateness ({lstm} and {tf} late-rate CIs overlap)"] = bool(overlap)
    return out


def _agents(results: pd.DataFrame) -> dict[str, str]:
    """policy → controller label of the PPO agents in the table (by their spec)."""
    if "spec" not in results:
        return {}
    found = {}
    for label, spec in results[["controller", "spec"]].drop_duplicates().itertuples(index=False):
        for policy in ("lstm", "transformer", "mlp"):
            if str(spec).startswith(f"ppo-{policy}:"):
                found[policy] = label
    return found


def _dominates(s: pd.DataFrame, a: str, b: str) -> bool:
    la, lb = s.loc[a, "late_rate_mean"], s.loc[b, "late_rate_mean"]
    wa, wb = s.loc[a, "wake_rate"], s.loc[b, "wake_rate"]
    return bool(la <= lb and wa <= wb and (la < lb or wa < wb))


def print_claims(results: pd.DataFrame) -> dict[str, bool | None]:
    s = controller_summary(results)
    print("\ncontroller            trips  late rate [95% CI]      wake-up rate [95% CI]")
    for _, r in s.iterrows():
        print(
            f"{r.controller:<20} {int(r.n_trips):>5}  {r.late_rate_mean:5.2f} "
            f"[{r.late_rate_lo:4.2f}, {r.late_rate_hi:4.2f}]     {r.wake_rate:5.2f} "
            f"[{r.wake_rate_lo:4.2f}, {r.wake_rate_hi:4.2f}]"
        )
    claims = check_claims(results)
    print("\npaper claims:")
    for claim, ok in claims.items():
        print(f"  {'holds  ' if ok else ('n/a    ' if ok is None else 'FAILS  ')} {claim}")
    return claims
