"""``sleepcruise bench mpc``'s shield entry on one section: the throughput beside the
autopilot's and the decision times it reports are measurements, not placeholders (no timing
is asserted: benchmarks report, tests check structure and sense)."""

from __future__ import annotations

import math

from controllers.baselines import FixedLevel
from toolkit.bench.mpc import _closed_loop
from toolkit.bench.shield import bench_shield


def test_the_shield_entry_measures_the_shielded_autopilot() -> None:
    ref = _closed_loop(lambda: FixedLevel(8.0), (0,), 1, False, "autopilot")
    autopilot = {"sim_seconds_per_wall_second": ref["sim_s"] / ref["wall_s"],
                 "simulated_s": ref["sim_s"]}
    out = bench_shield(8.0, (0,), 1, autopilot, _closed_loop, False)
    assert out["spec"] == "shield(actn:8)"
    assert out["decisions_first_trip"] > 100  # every 0.1 s over a section of ≥ 20 s
    assert 0 < out["interventions_first_trip"] <= out["decisions_first_trip"]  # level 8 is cut
    assert out["states_timed"] > 50
    d = out["decision_ms"]
    assert 0.0 < d["median"] <= d["p95"] <= d["max"] < 1.0  # compiled: far below a millisecond
    assert math.isfinite(out["vs_autopilot"]) and out["vs_autopilot"] > 0.0
    assert out["in_loop_ms_per_decision"] >= 0.0 and out["target_vs_autopilot"] == 0.5
