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
    return out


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
