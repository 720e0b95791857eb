"""The Ray path gives the same table as local processes.

Ray is an optional extra (``pip install -e ".[ray]"``); the dev install includes it, so this
test runs in CI rather than skipping.
"""

import pandas as pd
import ray

from toolkit import runner

ENV = {"route": {"length_m": 900.0}}
COLS = ["controller", "setting", "seed", "late_rate", "woke", "rel_max_movement",
        "accumulated_reward"]


def test_ray_matches_serial(tmp_path):
    args = (["actn:2", "actn:8"], [0], [0, 1])
    serial = runner.run_comparison(*args, tmp_path / "serial", env_config=ENV, workers=1,
                                   progress=False)
    try:
        on_ray = runner.run_comparison(*args, tmp_path / "ray", env_config=ENV,
                                       ray_address="local", progress=False)
    finally:
        ray.shutdown()
    key = ["controller", "setting", "seed"]
    pd.testing.assert_frame_equal(serial.sort_values(key)[COLS].reset_index(drop=True),
                                  on_ray.sort_values(key)[COLS].reset_index(drop=True))
