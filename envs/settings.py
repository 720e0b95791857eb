"""Traffic condition settings: a seeded family addressable by index (paper §V-A: 100 settings).

Setting ``i`` draws, from ``numpy.random.default_rng([SETTINGS_SEED, i])``, a traffic density,
signal timings, a road roughness class and a driver mix. The same index always gives the same
setting; settings apply as overrides on top of the config (``traffic.setting_index``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from envs.config import EnvConfig, make_env_config

SETTINGS_SEED = 20250606
ROUGHNESS_CHOICES = ("none", "A", "A", "B")


def traffic_setting(index: int) -> dict[str, Any]:
    """Config overrides (nested dict) of traffic condition setting ``index`` (≥ 0)."""
    if isinstance(index, bool) or not isinstance(index, int | np.integer) or index < 0:
        raise ValueError(f"traffic.setting_index = {index!r}: allowed an integer >= 0")
    rng = np.random.default_rng([SETTINGS_SEED, int(index)])
    green = float(rng.uniform(12.0, 30.0))
    red = float(rng.uniform(12.0, 30.0))
    headway = float(rng.uniform(1.0, 1.6))
    return {
        "traffic": {
            "density_veh_per_km": round(float(rng.uniform(2.0, 18.0)), 3),
            "desired_speed_factor_mean": round(float(rng.uniform(0.85, 1.05)), 4),
            "desired_speed_factor_std": round(float(rng.uniform(0.03, 0.12)), 4),
            "time_headway_s": [round(headway, 3), round(headway + 0.6, 3)],
            "signal_green_s": [round(green, 2), round(green + 10.0, 2)],
            "signal_red_s": [round(red, 2), round(red + 10.0, 2)],
            "conflict_probability": round(float(rng.uniform(0.1, 0.5)), 3),
        },
        "vehicle": {"roughness": ROUGHNESS_CHOICES[int(rng.integers(len(ROUGHNESS_CHOICES)))]},
    }


def apply_setting(config: EnvConfig) -> EnvConfig:
    """The config with its traffic setting's overrides applied (unchanged if none is set)."""
    idx = config.traffic.setting_index
    if idx is None:
        return config
    data = config.model_dump()
    for section, values in traffic_setting(idx).items():
        data[section].update(values)
    return make_env_config(data)
