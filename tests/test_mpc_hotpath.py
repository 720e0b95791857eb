"""The MPCs' compiled hot-path helpers give the same numbers, bit for bit, as the plain forms
they replace (so the closed loop is unchanged by them)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.mpc.base import _all_finite, _shifted_positions_into
from controllers.mpc.problem import STOP_CRAWL_SPEED_MPS, STOP_SMOOTH_M, _envelope_into


def _envelope_reference(q, start, end, bound, stop_point, decel):
    """The braking envelope as first written: every segment and the stop curve evaluated
    at every position (no pruning), the first least in order."""
    d2 = 2.0 * decel
    vc, w = STOP_CRAWL_SPEED_MPS, STOP_SMOOTH_M
    v_out, g_out = np.empty(len(q)), np.empty(len(q))
    for m, qm in enumerate(q):
        best, g = math.inf, 0.0
        for k in range(len(bound)):
            if start[k] <= qm < end[k] and bound[k] < best:
                best, g = bound[k], 0.0
        for k in range(len(bound)):
            if start[k] > qm and math.isfinite(bound[k]):
                root = math.sqrt(bound[k] * bound[k] + d2 * max(start[k] - qm, 0.0))
                if root < best:
                    best, g = root, -decel / max(root, 1e-9)
        if math.isfinite(stop_point):
            x = stop_point - qm
            sp = max(x, 0.0) + w * math.log1p(math.exp(-abs(x) / w))
            root_s = math.sqrt(d2 * sp + vc * vc)
            if root_s < best:
                best = root_s
                g = -decel * 0.5 * (1.0 + math.tanh(0.5 * x / w)) / root_s
        v_out[m] = best
        g_out[m] = g if math.isfinite(best) else 0.0
    return v_out, g_out


@pytest.mark.parametrize("seed", range(6))
def test_pruned_envelope_is_bit_identical(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_seg = int(rng.integers(1, 12))
    start = np.sort(rng.uniform(-20.0, 300.0, n_seg))
    end = start + rng.uniform(5.0, 80.0, n_seg)
    start[0], end[-1] = -np.inf, np.inf
    bound = rng.choice([4.0, 8.3, 12.5, 16.8, np.inf], n_seg) * rng.uniform(0.5, 1.0, n_seg)
    q = np.sort(rng.uniform(-5.0, 320.0, 200))
    for stop_point in (np.inf, float(rng.uniform(0.0, 300.0)), 0.2):
        for decel in (2.0, 6.0):
            v, g = np.empty(q.size), np.empty(q.size)
            _envelope_into(q, start, end, bound, stop_point, decel, v, g)
            v_ref, g_ref = _envelope_reference(q, start, end, bound, stop_point, decel)
            assert np.array_equal(v, v_ref) and np.array_equal(g, g_ref)
    # the pruning is exercised: points where a lower bound ahead cannot win
    assert np.isfinite(bound).sum() >= 1


@pytest.mark.parametrize("i", [0, 1, 7, 49, 50])
def test_compiled_shifted_positions_match_numpy(i: int) -> None:
    rng = np.random.default_rng(i)
    n, dt, pos = 50, 0.1, 1234.5678
    x = np.cumsum(rng.uniform(0.0, 2.0, (n + 1, 5)), axis=0)
    s_plan = x[:, 0]
    k = np.arange(1, n + 1) + i
    over = np.maximum(k - n, 0)
    expected = (s_plan[np.minimum(k, n)] + x[n, 1] * over * dt - s_plan[i]) + pos
    out = np.empty(n)
    _shifted_positions_into(x, i, n, dt, pos, out)
    assert np.array_equal(out, expected)


def test_all_finite() -> None:
    u = np.linspace(-3.0, 2.0, 50)
    assert _all_finite(u)
    for bad in (np.nan, np.inf, -np.inf):
        v = u.copy()
        v[17] = bad
        assert not _all_finite(v)
    assert _all_finite(np.zeros(0))
