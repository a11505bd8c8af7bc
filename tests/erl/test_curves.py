"""erl.run.curves: the bootstrap interval against closed forms and scipy, and the alignment of seeds."""

import itertools

import numpy as np
import pytest
from scipy import stats

from erl.run.curves import bootstrap_ci, difference_ci, format_interactions, summarize


def test_two_seeds_closed_form():
    # resample means of (0, 1): 0 w.p. 1/4, 0.5 w.p. 1/2, 1 w.p. 1/4 -> the 2.5 % / 97.5 % quantiles are 0 and 1
    lo, hi = bootstrap_ci(np.array([[0.0, 2.0], [1.0, 2.0]]))
    np.testing.assert_allclose(lo, [0.0, 2.0])
    np.testing.assert_allclose(hi, [1.0, 2.0])


def test_exact_interval_agrees_with_scipy_monte_carlo():
    rng = np.random.default_rng(0)
    values = rng.normal(size=(4, 6))
    lo, hi = bootstrap_ci(values)
    ref = stats.bootstrap((values,), np.mean, axis=0, vectorized=True, n_resamples=200_000,
                          method="percentile", rng=np.random.default_rng(1)).confidence_interval
    np.testing.assert_allclose(lo, ref.low, atol=0.03)
    np.testing.assert_allclose(hi, ref.high, atol=0.03)
    assert (lo <= values.mean(0)).all() and (values.mean(0) <= hi).all()


def test_many_seeds_monte_carlo_agrees_with_enumeration():
    values = np.array([[0.0], [0.2], [0.1], [0.9], [0.5], [0.4], [0.3]])  # 7 seeds: scipy's draws
    means = values[np.array(list(itertools.product(range(7), repeat=7)))].mean(axis=1)
    lo, hi = bootstrap_ci(values)
    assert lo[0] == pytest.approx(np.quantile(means, 0.025, method="inverted_cdf"), abs=0.01)
    assert hi[0] == pytest.approx(np.quantile(means, 0.975, method="inverted_cdf"), abs=0.01)


def test_difference_of_two_groups_closed_form():
    # each group's resample means: 0 w.p. 1/4, 0.5 w.p. 1/2, 1 w.p. 1/4 (a = (0, 1)) or 0 surely (b = (0, 0)),
    # so a - b spans [0, 1]; with b = (0, 1) too, -1 and 1 each have probability 1/16 > 2.5 %
    assert difference_ci([0.0, 1.0], [0.0, 0.0]) == pytest.approx((0.5, 0.0, 1.0))
    assert difference_ci([0.0, 1.0], [0.0, 1.0]) == pytest.approx((0.0, -1.0, 1.0))
    # one seed per group: no spread, the interval is the difference itself
    assert difference_ci([0.7], [0.2]) == pytest.approx((0.5, 0.5, 0.5))


@pytest.mark.parametrize("sizes", [(4, 4), (3, 5), (8, 7)])
def test_difference_interval_agrees_with_an_independent_monte_carlo(sizes):
    """Exact enumeration (up to 6 seeds) or scipy's draws, against 200,000 two-sample resamples drawn here."""
    rng = np.random.default_rng(sum(sizes))
    a, b = rng.normal(0.6, 0.1, size=sizes[0]), rng.normal(0.5, 0.1, size=sizes[1])
    diff, lo, hi = difference_ci(a, b)
    draws = np.random.default_rng(2)
    ref = (a[draws.integers(0, a.size, size=(200_000, a.size))].mean(1)
           - b[draws.integers(0, b.size, size=(200_000, b.size))].mean(1))
    assert diff == pytest.approx(a.mean() - b.mean(), abs=1e-12)
    assert lo == pytest.approx(np.quantile(ref, 0.025), abs=0.005)
    assert hi == pytest.approx(np.quantile(ref, 0.975), abs=0.005)


def test_difference_bad_values_are_named():
    with pytest.raises(ValueError, match="b holds no seeds"):
        difference_ci([0.5], [])
    with pytest.raises(ValueError, match="a holds 1 NaN/inf"):
        difference_ci([0.5, np.nan], [0.1])
    with pytest.raises(ValueError, match="level must lie in"):
        difference_ci([0.5], [0.1], level=0)


def test_bad_values_are_named():
    with pytest.raises(ValueError, match="1 NaN/inf"):
        bootstrap_ci(np.array([[0.0, np.nan], [1.0, 1.0]]))
    with pytest.raises(ValueError, match="at least one seed"):
        bootstrap_ci(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="level must lie in"):
        bootstrap_ci(np.zeros((2, 3)), level=1.5)


def test_seeds_align_on_what_all_reached_and_short_seeds_are_named():
    x = np.arange(1, 11) * 100.0
    seeds = {0: (x, np.linspace(0, 1, 10)), 1: (x[:6], np.linspace(0, 0.5, 6)), 2: (x, np.full(10, np.nan))}
    seeds[2][1][::2] = 0.25  # NaN where that seed did not evaluate
    c = summarize(seeds)
    np.testing.assert_array_equal(c.x, [100.0, 300.0, 500.0])  # where all three have a value, up to seed 1's end
    assert c.seeds == [0, 1, 2] and c.short_seeds == {1: 600.0, 2: 900.0} and c.longest == 1000.0
    np.testing.assert_allclose(c.mean, (np.linspace(0, 1, 10)[[0, 2, 4]] + np.linspace(0, 0.5, 6)[[0, 2, 4]] + 0.25) / 3)
    assert c.at(250) == 1 and c.at(10_000) is None


def test_seeds_on_different_grids_are_interpolated_inside_the_common_range():
    c = summarize({0: ([0.0, 10.0], [0.0, 1.0]), 1: ([5.0, 15.0], [1.0, 2.0])})
    np.testing.assert_array_equal(c.x, [5.0, 10.0])
    np.testing.assert_allclose(c.per_seed, [[0.5, 1.0], [1.0, 1.5]])


def test_format_interactions():
    assert format_interactions(1_520_000) == "1.52 M" and format_interactions(32_000) == "32 k"
    assert format_interactions(2_500) == "2.5 k" and format_interactions(5_000_800) == "5 M"
