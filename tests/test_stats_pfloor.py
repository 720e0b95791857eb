"""p-values at the bootstrap's resampling floor (analysis.stats): the floor, its text, which
Holm-adjusted p's are only bounds, and the resamples a family of tests needs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis.stats import (
    P_FLOOR_HEADROOM,
    at_floor,
    bootstrap_one_sided_p,
    bootstrap_p_floor,
    bootstrap_p_value,
    format_p,
    holm,
    holm_bounds,
    required_n_boot,
)


def test_floor_is_the_smallest_bootstrap_p() -> None:
    b = np.r_[np.ones(99), np.nan]  # every replicate on one side; the NaN does not count
    assert bootstrap_p_floor(b) == pytest.approx(2 / 100)
    assert bootstrap_p_value(b) == pytest.approx(bootstrap_p_floor(b))
    assert bootstrap_p_floor(b, sides=1) == pytest.approx(1 / 100)
    assert bootstrap_one_sided_p(b, 0.0, "greater") == pytest.approx(bootstrap_p_floor(b, 1))
    assert at_floor(bootstrap_p_value(b), bootstrap_p_floor(b))
    assert not at_floor(0.03, 0.02) and not at_floor(math.nan, 0.02)
    assert math.isnan(bootstrap_p_floor(np.array([np.nan])))
    with pytest.raises(ValueError, match="sides must be 1 or 2, got 3"):
        bootstrap_p_floor(b, sides=3)


def test_format_p_marks_bounds() -> None:
    assert format_p(0.0123, 2 / 10_001) == "0.0123"
    assert format_p(2 / 10_001, 2 / 10_001) == "≤ 0.0002"
    # a bound is rounded up, never down: 2/8001 = 0.00024997 -> 0.00025
    assert format_p(2 / 8001, 2 / 8001) == "≤ 0.00025"
    assert format_p(0.00012301, bound=True) == "≤ 0.000124"
    assert format_p(0.04) == "0.04" and format_p(math.nan) == "n/a"


def test_holm_bounds_follow_the_censored_terms() -> None:
    floor = 2 / 10_001
    p = np.array([floor, 0.03, 0.2, np.nan])
    cen = np.array([True, False, False, False])
    adj = holm(p)
    np.testing.assert_allclose(adj[:3], [3 * floor, 0.06, 0.2])
    # the first is 3 x a bound; the others are pinned by measured p's
    assert list(holm_bounds(p, cen)) == [True, False, False, False]
    # a censored term that dominates the running maximum makes a later p a bound too
    p = np.array([0.01, 0.012])
    assert list(holm(p)) == pytest.approx([0.02, 0.02])
    assert list(holm_bounds(p, [True, False])) == [True, True]
    assert list(holm_bounds(p, [False, False])) == [False, False]
    with pytest.raises(ValueError, match="censored has shape"):
        holm_bounds(p, [True])


@pytest.mark.parametrize(("m", "alpha"), [(1, 0.05), (8, 0.05), (38, 0.05), (100, 0.01)])
def test_required_n_boot_puts_the_floor_below_alpha_over_m(m: int, alpha: float) -> None:
    b = required_n_boot(m, alpha)
    target = alpha / (P_FLOOR_HEADROOM * m)
    assert 2 / (b + 1) <= target < 2 / b  # the smallest such B
    assert 2 / (b + 1) < alpha / m
    assert required_n_boot(m, alpha, sides=1) < b
    assert required_n_boot(38, 0.05) == 15_199


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"n_tests": 0, "alpha": 0.05}, "n_tests must be an integer >= 1, got 0"),
    ({"n_tests": 3, "alpha": 1.5}, r"alpha must lie in \(0, 1\), got 1.5"),
    ({"n_tests": 3, "alpha": 0.05, "sides": 0}, "sides must be 1 or 2, got 0"),
    ({"n_tests": 3, "alpha": 0.05, "headroom": 0}, "headroom must be an integer >= 1, got 0"),
])
def test_required_n_boot_bad_input(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        required_n_boot(**kwargs)


def test_holm_with_bounds_is_holm_and_its_bounds_at_once() -> None:
    from analysis.stats import at_floor, holm, holm_bounds, holm_with_bounds

    p = np.array([2 / 10_001, 0.01, 0.04, np.nan])
    floors = np.array([2 / 10_001] * 4)
    adjusted, bound = holm_with_bounds(p, floors)
    np.testing.assert_array_equal(adjusted, holm(p))
    np.testing.assert_array_equal(bound, holm_bounds(p, [at_floor(x, f) for x, f in
                                                          zip(p, floors, strict=True)]))
    assert bound[0] and not bound[1]
    empty = holm_with_bounds([], [])
    assert empty[0].size == 0 and empty[1].size == 0
    with pytest.raises(ValueError, match="differ in shape"):
        holm_with_bounds([0.1, 0.2], [0.01])
