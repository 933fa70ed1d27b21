"""Statistics that hold at small N: each expected value computed another way
(scipy's distributions, a hand enumeration of sign flips or of bootstrap resamples)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy import stats

from rollouts.metrics import (
    cluster_bootstrap_mean_ci,
    paired_comparison,
    supports_difference,
    wilcoxon_signed_rank,
)


def signflip_p(differences) -> float:
    """Two-sided Wilcoxon p by brute force: every sign pattern of the nonzero |d| (mid-ranks for
    ties) is equally likely under H0; p = 2 * min(P(W+ <= w), P(W+ >= w)), capped at 1."""
    d = np.asarray(differences, dtype=float)
    d = d[d != 0]
    ranks = stats.rankdata(np.abs(d))
    observed = ranks[d > 0].sum()
    sums = np.array([ranks[np.array(signs, dtype=bool)].sum() for signs in itertools.product([0, 1], repeat=len(d))])
    return min(1.0, 2 * min(np.mean(sums <= observed + 1e-9), np.mean(sums >= observed - 1e-9)))


def test_one_pair_reports_no_t_test_no_effect_size_no_interval_and_is_not_significant():
    r = paired_comparison([2], [1])
    assert math.isnan(r["p_paired_t"]) and math.isnan(r["cohens_dz"])  # today: p = 0, d_z = inf
    assert all(math.isnan(v) for v in r["difference_ci95"])
    assert "1 pair" in r["unavailable"]["p_paired_t"] and "at least 2" in r["unavailable"]["cohens_dz"]
    # One nonzero difference: + and - are equally likely under H0, so the exact two-sided p is 1.
    assert r["p_wilcoxon"] == 1.0 == signflip_p([1.0]) and r["wilcoxon"]["method"] == "exact"
    assert r["mean_difference"] == 1.0 and r["significant"] is False and not supports_difference(r)


def test_zero_variance_of_differences_is_not_a_certain_effect():
    treated, control = [2, 3, 4, 5, 6, 7], [1, 2, 3, 4, 5, 6]  # every difference is +1
    r = paired_comparison(treated, control)
    assert (
        math.isnan(r["p_paired_t"]) and math.isnan(r["cohens_dz"]) and "zero variance" in r["unavailable"]["p_paired_t"]
    )
    # Only the all-plus and all-minus sign patterns are as extreme: p = 2 / 2^6 (ties: mid-ranks).
    assert r["p_wilcoxon"] == pytest.approx(2 / 2**6) == signflip_p(np.ones(6))
    assert r["test"] == "wilcoxon" and r["significant"] is False  # no interval: nothing to colour
    # Rounding is not variance: 0.3 - 0.1 and 0.5 - 0.3 differ in the last bit only.
    rounded = paired_comparison([0.3, 0.5, 0.7], [0.1, 0.3, 0.5])
    assert math.isnan(rounded["p_paired_t"]) and "zero variance" in rounded["unavailable"]["cohens_dz"]


def test_all_zero_differences():
    r = paired_comparison([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    assert math.isnan(r["p_wilcoxon"]) and "all 3 differences are zero" in r["unavailable"]["p_wilcoxon"]
    assert r["test"] is None and r["significant"] is False


@pytest.mark.parametrize(
    "differences",
    [
        [0.8, -0.3, 1.7, 2.2, -1.1, 0.45, 1.3, 2.9],  # distinct, no zeros: scipy's exact is valid
        [1.0, 1.0, -1.0, 2.0, 2.0, 3.0, -3.0, 4.0, 0.5],  # ties
        [0.0, 0.0, 1.5, -0.5, 2.5, 1.5, 3.0],  # zeros (dropped) and ties
    ],
)
def test_wilcoxon_is_exact_at_small_n_ties_and_zeros_included(differences):
    w = wilcoxon_signed_rank(differences)
    assert w["p"] == pytest.approx(signflip_p(differences), abs=1e-12)
    d = np.asarray(differences)
    assert w["zeros"] == int((d == 0).sum()) and w["nonzero"] == int((d != 0).sum())
    assert w["min_attainable_p"] == pytest.approx(2.0 ** (1 - w["nonzero"]))
    if w["method"] == "exact":  # no ties: scipy's exact distribution
        assert w["p"] == pytest.approx(stats.wilcoxon(d[d != 0], method="exact").pvalue)
    else:
        assert "ties" in w["method"]


def test_t_test_matches_scipy_where_it_is_defined():
    rng = np.random.default_rng(3)
    control = rng.normal(10, 2, 12)
    treated = control + rng.normal(0.4, 1.0, 12)
    r = paired_comparison(treated, control)
    diff = treated - control
    assert r["p_paired_t"] == pytest.approx(stats.ttest_1samp(diff, 0).pvalue)
    assert r["cohens_dz"] == pytest.approx(diff.mean() / diff.std(ddof=1)) and r["unavailable"] == {}
    assert r["p_wilcoxon"] == pytest.approx(signflip_p(diff))


def test_significance_needs_the_stated_test_as_well_as_the_interval():
    # Three pairs, all positive: the percentile bootstrap interval [~1.0, ~3.0] excludes zero (the
    # old colouring rule), but the paired t-test with 2 degrees of freedom does not reject.
    r = paired_comparison([2.0, 2.5, 4.0], [1.0, 1.0, 1.0])
    diff = np.array([1.0, 1.5, 3.0])
    t = diff.mean() / (diff.std(ddof=1) / math.sqrt(3))
    assert r["p_paired_t"] == pytest.approx(2 * stats.t.sf(t, df=2)) and r["p_paired_t"] > 0.05
    assert r["difference_ci95"][0] > 0 and r["significant"] is False
    strong = paired_comparison(np.arange(10) + 5.0 + np.linspace(0, 0.5, 10), np.arange(10.0))
    assert strong["p_paired_t"] < 0.05 and strong["difference_ci95"][0] > 0 and strong["significant"] is True


def test_cluster_bootstrap_resamples_demos_not_steps():
    """40 demos of 7 steps, each demo a shared offset plus small step noise. Resampling demos, the
    bootstrap mean has variance s^2 / G (s^2: the plug-in variance of the demo means, equal demo
    sizes), so the 95 % interval is about 2 * 1.96 * s / sqrt(G) wide; a step bootstrap is far narrower."""
    rng = np.random.default_rng(0)
    groups, steps = 40, 7
    offsets = rng.normal(0, 1.0, groups)
    values = np.repeat(offsets, steps) + rng.normal(0, 0.05, groups * steps)
    demos = np.repeat([f"demo_{g}" for g in range(groups)], steps)
    low, high = cluster_bootstrap_mean_ci(values, demos, seed=1, resamples=20000)
    demo_means = values.reshape(groups, steps).mean(axis=1)
    expected = 2 * 1.96 * demo_means.std(ddof=0) / math.sqrt(groups)
    assert high - low == pytest.approx(expected, rel=0.08)
    assert low < values.mean() < high
    step_low, step_high = cluster_bootstrap_mean_ci(values, np.arange(len(values)), seed=1)  # steps as units
    assert (step_high - step_low) < (high - low) / 2


def test_cluster_bootstrap_of_two_demos_spans_their_means_by_enumeration():
    # Two demos of equal size: resamples are {1,1}, {2,2} (each 1/4) and {1,2} (1/2), so the pooled
    # mean takes the two demo means and their average; the 2.5 / 97.5 % quantiles are the demo means.
    values = [1.0, 2.0, 10.0, 12.0]
    low, high = cluster_bootstrap_mean_ci(values, ["a", "a", "b", "b"], seed=0)
    assert (low, high) == (1.5, 11.0)
    assert all(math.isnan(v) for v in cluster_bootstrap_mean_ci(values, ["a"] * 4))
