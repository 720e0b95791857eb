"""Property: random levels on random traffic settings never give NaN, negative speed, or an
unreported collision."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from envs.gym.env import SleepCruiseEnv


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    setting=st.integers(0, 99),
    seed=st.integers(0, 10_000),
    levels=st.lists(st.floats(0.0, 10.0), min_size=4, max_size=4),
)
def test_random_levels_stay_physical(setting, seed, levels):
    env = SleepCruiseEnv(
        {
            "route": {"length_m": 1200.0},
            "traffic": {"setting_index": setting},
            "sleep": {"threshold_mps2": 50.0},
        },
        record_ticks=True,
    )
    obs, _ = env.reset(seed=seed)
    for lvl in levels:
        obs, r, term, trunc, info = env.step([lvl])
        assert np.all(np.isfinite(obs)) and np.isfinite(r)
        if term or trunc:
            break
    rec = env.trip_record()
    t = rec.ticks
    for name in ("speed_mps", "position_m", "accel_long_mps2", "wrist_true_mps2"):
        assert np.all(np.isfinite(t[name])), name
    assert np.all(t["speed_mps"] >= 0.0)
    assert np.all(np.diff(t["position_m"]) >= 0.0)
    # a bumper overlap with the lead vehicle must be reported as a collision in its section
    gap = t["lead_gap_m"]
    for _i, row in rec.sections.iterrows():
        in_section = t["section"] == row["section"]
        if np.any(gap[in_section] < 0.0):
            assert row["collisions"] > 0
