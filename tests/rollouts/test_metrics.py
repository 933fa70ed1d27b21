"""Statistics: Wilson, bootstrap, paired tests and length control, each checked another way."""

import math

import numpy as np
import pytest

from rollouts.metrics import (
    bootstrap_mean_ci,
    episode_metrics,
    grasp_onset,
    length_controlled_displacement,
    mcnemar_exact,
    paired_comparison,
    wilson_interval,
)


def test_wilson_interval_matches_the_closed_form_at_known_points():
    low, high = wilson_interval(0, 10)
    assert low == 0.0 and high == pytest.approx(0.2775, abs=1e-4)  # textbook value
    low, high = wilson_interval(8, 10)
    assert (low, high) == (pytest.approx(0.4902, abs=1e-4), pytest.approx(0.9433, abs=1e-4))


def test_bootstrap_ci_brackets_the_mean_and_shrinks_with_n():
    rng = np.random.default_rng(0)
    small, large = rng.normal(1, 1, 20), rng.normal(1, 1, 2000)
    lo_s, hi_s = bootstrap_mean_ci(small)
    lo_l, hi_l = bootstrap_mean_ci(large)
    assert lo_s < small.mean() < hi_s and (hi_l - lo_l) < (hi_s - lo_s) / 5


def test_paired_comparison_against_scipy_and_by_hand():
    from scipy import stats

    rng = np.random.default_rng(1)
    control = rng.normal(10, 2, 30)
    treated = control + rng.normal(1.0, 0.5, 30)  # a paired +1 effect
    r = paired_comparison(treated, control)
    diff = treated - control
    assert r["mean_difference"] == pytest.approx(diff.mean())
    assert r["cohens_dz"] == pytest.approx(diff.mean() / diff.std(ddof=1))
    assert r["p_paired_t"] == pytest.approx(stats.ttest_1samp(diff, 0).pvalue)
    assert r["difference_ci95"][0] < 1.0 < r["difference_ci95"][1] and r["p_paired_t"] < 1e-6
    null = paired_comparison(control + rng.normal(0, 0.5, 30), control)
    assert null["p_paired_t"] > 0.01 or null["difference_ci95"][0] < 0 < null["difference_ci95"][1]


def test_mcnemar_counts_discordant_pairs():
    t = [1, 1, 1, 0, 1, 1, 0, 1]
    c = [0, 0, 1, 0, 0, 1, 0, 0]
    r = mcnemar_exact(t, c)
    assert (r["gained"], r["lost"]) == (4, 0) and r["p_mcnemar"] == pytest.approx(0.125)


def test_length_control_truncates_to_the_shorter_episode():
    fast_then_stop = np.concatenate([np.linspace(0, 1, 11)[:, None] * [1, 0, 0], np.ones((30, 1)) * [1, 0, 0]])
    steady = np.linspace(0, 2, 41)[:, None] * [1, 0, 0]
    a, b = length_controlled_displacement(fast_then_stop[:11], steady)
    assert a == pytest.approx(0.1) and b == pytest.approx(0.05)
    assert episode_metrics(steady, np.zeros((40, 7)))["displacement_per_step"] == pytest.approx(0.05)


def test_carry_peak_height_is_the_highest_point_between_grasp_and_release():
    import math

    from rollouts.metrics import carry_peak_height, episode_metrics

    # start high (0.30, the start pose), open and descend, close (grasp), lift to 0.22, open at 0.12
    z = [0.30, 0.20, 0.10, 0.05, 0.05, 0.12, 0.22, 0.18, 0.12, 0.12, 0.25]
    grip = [-1, -1, -1, 1, 1, 1, 1, 1, -1, -1]
    path = np.array([[0.0, 0.0, h] for h in z])
    actions = np.zeros((len(grip), 7))
    actions[:, 6] = grip
    assert carry_peak_height(path, actions) == 0.22  # not 0.30 (start) nor 0.25 (after release)
    assert episode_metrics(path, actions)["peak_height"] == 0.30
    actions[:, 6] = 1.0  # closed from the start: nothing carried
    assert math.isnan(carry_peak_height(path, actions))
    assert episode_metrics(path, actions)["peak_carry_height"] is None  # JSON null, so records compare equal
    actions[:, 6] = -1.0  # never closed
    assert math.isnan(carry_peak_height(path, actions))


def test_grasp_onset_is_the_closing_step_as_a_share_of_the_episode():
    actions = np.zeros((10, 7))
    actions[:, 6] = [-1, -1, -1, 1, 1, 1, 1, 1, -1, -1]  # opens, closes at step 3 of 10
    assert grasp_onset(actions) == 0.3
    slower = np.repeat(actions, 2, axis=0)  # the same episode at half speed grasps at the same share
    assert grasp_onset(slower) == 0.3
    actions[:, 6] = 0.2  # a half-open command is neither: nothing grasped
    assert math.isnan(grasp_onset(actions))
    actions[:, 6] = [1, 1, -1, -1, 0.9, -1, -1, -1, -1, -1]  # closed first does not count; 0.9 closes
    assert grasp_onset(actions) == 0.4
