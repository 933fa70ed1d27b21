"""Minimum detectable effects at 80 % power, each checked another way: by
simulating the test it stands for, and by the large-N normal closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from rollouts.metrics import (
    ALPHA,
    MDE_METHODS,
    POWER,
    mcnemar_exact,
    paired_comparison,
    paired_mde,
    proportion_mde,
    summarize_experiment,
)

Z = stats.norm.ppf(1 - ALPHA / 2) + stats.norm.ppf(POWER)  # 2.80: the normal-approximation multiplier


@pytest.mark.parametrize("n", [4, 12, 30])
def test_paired_mde_gives_80_percent_power_in_simulated_paired_t_tests(n):
    sd = 0.7
    mde = paired_mde(sd, n)
    rng = np.random.default_rng(n)
    sims = 20_000
    differences = rng.normal(mde, sd, size=(sims, n))
    rejected = stats.ttest_1samp(differences, 0.0, axis=1).pvalue < ALPHA
    # 20,000 simulated experiments: a binomial standard error of 0.0028 around the target power
    assert rejected.mean() == pytest.approx(POWER, abs=0.012)


def test_paired_mde_matches_the_normal_closed_form_at_large_n_and_scales_with_sd():
    assert paired_mde(1.0, 5000) == pytest.approx(Z / math.sqrt(5000), rel=2e-3)
    assert paired_mde(2.0, 30) == pytest.approx(2 * paired_mde(1.0, 30), rel=1e-9)
    assert paired_mde(1.0, 30) > Z / math.sqrt(30)  # small N: the t distribution costs power
    assert math.isnan(paired_mde(1.0, 1)) and math.isnan(paired_mde(0.0, 10)) and math.isnan(paired_mde(math.nan, 10))
    assert paired_mde(1.0, 2) > paired_mde(1.0, 3) > paired_mde(1.0, 10)


@pytest.mark.parametrize("p0", [0.3, 0.5, 0.8])
def test_success_mde_gives_80_percent_power_to_a_simulated_two_proportion_z_test(p0):
    """The arcsine MDE, simulated with another statistic (the pooled two-proportion z test)."""
    n, sims = 300, 40_000
    rise, fall = proportion_mde(p0, n)
    rng = np.random.default_rng(int(p0 * 100))
    for p1 in (p0 + rise, p0 - fall):
        a, b = rng.binomial(n, p0, sims) / n, rng.binomial(n, p1, sims) / n
        pooled = (a + b) / 2
        z = (b - a) / np.sqrt(np.maximum(pooled * (1 - pooled), 1e-12) * 2 / n)
        assert np.mean(np.abs(z) > stats.norm.ppf(1 - ALPHA / 2)) == pytest.approx(POWER, abs=0.02), (p0, p1)


def test_success_mde_agrees_with_the_unpooled_normal_power_formula_and_its_bounds():
    """Fleiss' normal-approximation power at p1 = p0 +- MDE, a closed form other than the arcsine's."""
    n = 200
    for p0 in (0.2, 0.5, 0.7):
        rise, fall = proportion_mde(p0, n)
        for p1 in (p0 + rise, p0 - fall):
            pbar = (p0 + p1) / 2
            power = stats.norm.cdf(
                (abs(p1 - p0) - stats.norm.ppf(1 - ALPHA / 2) * math.sqrt(2 * pbar * (1 - pbar) / n))
                / math.sqrt((p0 * (1 - p0) + p1 * (1 - p1)) / n)
            )
            assert power == pytest.approx(POWER, abs=0.015), (p0, p1)
    rise, fall = proportion_mde(1.0, 30)  # all succeed: only a fall can be detected
    assert rise is None and 0 < fall < 0.2
    rise, fall = proportion_mde(0.0, 30)
    assert fall is None and 0 < rise < 0.2
    assert proportion_mde(0.5, 0) == (None, None)
    assert proportion_mde(0.5, 120)[0] == pytest.approx(proportion_mde(0.5, 30)[0] / 2, rel=0.1)  # ~ 1/sqrt(N)


def _record(condition, episode, speed, success):
    positions = np.cumsum(np.full((9, 3), speed / math.sqrt(3)), axis=0)
    return {
        "condition": condition,
        "condition_name": condition.split("@")[0],
        "condition_type": "unsteered" if condition == "unsteered" else "vector",
        "params": {},
        "task": "stove_on",
        "style": "",
        "episode": episode,
        "error": None,
        "success": success,
        "eef_positions": positions.tolist(),
        "metrics": {
            "displacement_per_step": speed,
            "displacement_z_per_step": speed / 3,
            "action_norm_per_step": speed,
            "peak_height": 0.2,
            "length": 8,
        },
    }


def test_summary_and_report_rows_state_the_mde_of_each_comparison():
    from steering.experiment.report import _comparison_html, markdown_rows

    rng = np.random.default_rng(1)
    n = 30
    base, steered = rng.normal(0.010, 0.002, n), rng.normal(0.009, 0.002, n)
    won, lost = rng.random(n) < 0.8, rng.random(n) < 0.6
    episodes = [_record("unsteered", i, base[i], bool(won[i])) for i in range(n)] + [
        _record("v@alpha=2.0", i, steered[i], bool(lost[i])) for i in range(n)
    ]
    summary = summarize_experiment(episodes)
    assert summary["power"] == {"level": POWER, "alpha": ALPHA, "methods": MDE_METHODS}
    comp = summary["comparisons"][0]
    d, m = comp["displacement_per_step"], comp["success"]
    sd = float(np.std(steered - base, ddof=1))
    assert d["mde80"] == pytest.approx(paired_mde(sd, n))
    assert d["mde80_relative"] == pytest.approx(d["mde80"] / base.mean())
    assert (m["mde80_rise"], m["mde80_fall"]) == proportion_mde(won.mean(), n)
    cell = next(r for r in markdown_rows(summary) if r["condition"] == "v@alpha=2.0")["vs unsteered (paired)"]
    assert f"MDE80 ±{d['mde80_relative'] * 100:.1f} %" in cell
    assert f"success -{m['mde80_fall'] * 100:.0f} pp / +{m['mde80_rise'] * 100:.0f} pp" in cell
    _, html_text = _comparison_html(comp)
    assert f"&plusmn;{d['mde80'] * 1000:.2f} mm" in html_text and "MDE<sub>80</sub> -" in html_text


def test_mde_is_unavailable_with_its_reason_where_the_sd_is():
    r = paired_comparison([2, 3, 4], [1, 2, 3])  # zero variance of the differences
    assert math.isnan(r["mde80"]) and "zero variance" in r["unavailable"]["mde80"]
    one = paired_comparison([2.0], [1.0])
    assert math.isnan(one["mde80"]) and "1 pair" in one["unavailable"]["mde80"]
    m = mcnemar_exact([True, False, True], [True, True, True])
    assert m["mde80_rise"] is None and m["mde80_fall"] == proportion_mde(1.0, 3)[1]
