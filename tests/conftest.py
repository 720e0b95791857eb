"""Shared fixtures: small, fast env configurations."""

import matplotlib

matplotlib.use("Agg")

import pytest  # noqa: E402

SHORT = {"route": {"length_m": 1200.0, "checkpoint_spacing_m": 300.0}}


@pytest.fixture
def short_config() -> dict:
    return {"route": dict(SHORT["route"])}
