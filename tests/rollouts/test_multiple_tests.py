"""Corrections across a declared family of tests: Holm against its step-down procedure and a worked
example, Benjamini-Hochberg against scipy's, the family an experiment summary records, and the
spec's `family` key validated before any episode."""

from __future__ import annotations

import json
import math
from dataclasses import asdict

import numpy as np
import pytest
from scipy import stats

from rollouts.metrics import SCENE_METRICS, summarize_experiment
from rollouts.multiple_tests import FAMILY_METRICS, TestFamily, adjust_p_values, apply_family, family_from_mapping
from steering.experiment.run import _check_or_write_spec
from steering.experiment.spec import SpecError
from steering.experiment.validation import parse_spec


def holm_rejections(p_values: list[float], alpha: float) -> set[int]:
    """Holm's procedure as published: reject in order of p while p_(k) < alpha / (m - k + 1)."""
    order = np.argsort(p_values, kind="stable")
    rejected = set()
    for k, i in enumerate(order):
        if p_values[i] >= alpha / (len(p_values) - k):
            break
        rejected.add(int(i))
    return rejected


def test_holm_worked_example():
    # sorted 0.005 x 4 = 0.02, 0.01 x 3 = 0.03, 0.03 x 2 = 0.06, 0.04 x 1 = 0.04 -> kept monotone: 0.06
    assert adjust_p_values([0.01, 0.04, 0.03, 0.005], "holm") == pytest.approx([0.03, 0.06, 0.06, 0.02])


@pytest.mark.parametrize("seed", range(20))
def test_holm_adjusted_p_rejects_what_the_step_down_procedure_rejects(seed):
    rng = np.random.default_rng(seed)
    p = list(np.concatenate([rng.uniform(0, 0.02, 4), rng.uniform(0, 1, 8)]))
    adjusted = adjust_p_values(p, "holm")
    for alpha in (0.01, 0.05, 0.1):
        assert {i for i, q in enumerate(adjusted) if q < alpha} == holm_rejections(p, alpha)
    assert all(q >= raw for q, raw in zip(adjusted, p)) and max(adjusted) <= 1.0


@pytest.mark.parametrize("seed", range(10))
def test_benjamini_hochberg_equals_scipy(seed):
    p = np.random.default_rng(seed).uniform(0, 0.2, 15)
    assert adjust_p_values(list(p), "bh") == pytest.approx(list(stats.false_discovery_control(p, method="bh")))


def test_untestable_p_counts_in_the_family_as_one():
    assert adjust_p_values([0.01, math.nan], "holm") == pytest.approx([0.02, 1.0])
    assert adjust_p_values([0.01, math.nan], "none") == pytest.approx([0.01, 1.0])
    with pytest.raises(ValueError, match="bonferroni"):
        adjust_p_values([0.1], "bonferroni")


def comparison(kind: str, p_t: float, p_success: float, low: float = 0.1) -> dict:
    paired = {"test": "paired_t", "p_paired_t": p_t, "difference_ci95": (low, low + 1)}
    return {"baseline_kind": kind, "displacement_per_step": paired, "success": {"p_mcnemar": p_success}}


def test_family_adjusts_only_its_members():
    comparisons = [
        comparison("unsteered", 0.01, 0.5),
        comparison("unsteered", 0.02, 0.01),
        comparison("matched_random", 0.001, 0.9),
    ]
    family = TestFamily(metrics=("displacement_per_step",), baselines=("unsteered",), correction="holm")
    recorded = apply_family(comparisons, family)
    assert recorded["tests"] == 2 and recorded["rejected"] == 2
    assert [c["displacement_per_step"]["p_adjusted"] for c in comparisons[:2]] == pytest.approx([0.02, 0.02])
    assert "p_adjusted" not in comparisons[2]["displacement_per_step"] and "p_adjusted" not in comparisons[0]["success"]


def test_interval_through_zero_is_not_significant_after_correction():
    comparisons = [comparison("unsteered", 0.001, 0.5, low=-0.5)]
    apply_family(comparisons, TestFamily())
    assert not comparisons[0]["displacement_per_step"]["significant_adjusted"]
    assert comparisons[0]["success"]["p_adjusted"] == pytest.approx(0.5)  # the larger of two p: x 1


SPEC = {"model": "expert", "tasks": ["stove_on"], "conditions": [{"name": "unsteered", "type": "unsteered"}]}


def test_spec_family_is_read_and_declared():
    spec = parse_spec({**SPEC, "family": {"metrics": ["peak_carry_height"], "correction": "bh"}})
    family = family_from_mapping(spec.family)
    assert family.declared and family.correction == "bh" and family.metrics == ("peak_carry_height",)
    assert family.baselines == TestFamily().baselines and not family_from_mapping(None).declared


@pytest.mark.parametrize(
    "family, named",
    [
        ({"correction": "bonferroni"}, "family'.correction"),
        ({"metrics": ["speed"]}, "family'.metrics"),
        ({"baselines": []}, "family'.baselines"),
        ({"alpha": 1.5}, "family'.alpha"),
        ({"tests": 3}, "'tests'"),
        ("holm", "expected a mapping"),
    ],
)
def test_bad_family_is_named(family, named):
    with pytest.raises(SpecError, match=named):
        parse_spec({**SPEC, "family": family})


def test_a_run_recorded_before_families_resumes_and_a_changed_family_is_refused(tmp_path):
    spec = parse_spec(SPEC)
    old = {k: v for k, v in asdict(spec).items() if k != "family"}  # spec.json as written before `family`
    (tmp_path / "spec.json").write_text(json.dumps(old))
    _check_or_write_spec(tmp_path, spec)  # the default family: the same experiment
    declared = parse_spec({**SPEC, "family": {"correction": "bh"}})
    with pytest.raises(SpecError, match="family"):
        _check_or_write_spec(tmp_path, declared)  # the family is part of the declared experiment


def test_a_family_can_hold_the_scene_read_outs_and_the_summary_compares_them_by_seed():
    """Each scene metric is a paired comparison of an experiment summary (the change by hand), a family
    may declare it, and a run recorded before the read-outs has none (its measure sits out as untestable)."""
    assert set(SCENE_METRICS) < set(FAMILY_METRICS)
    rng = np.random.default_rng(0)
    opened = rng.normal(0.0, 0.01, 12)
    episodes = []
    for condition, shift in (("unsteered", 0.0), ("open@alpha=2", 0.05)):
        for i, base in enumerate(opened):
            metrics = {"displacement_per_step": 0.01, "peak_height": 0.3, "displacement_z_per_step": 0.002}
            opened_now = base + (shift + 0.001 * i if shift else 0.0)
            metrics.update(drawer_opened=opened_now, knob_turned=0.0, bowl_front_of_plate=0.0)
            episodes.append(
                {
                    "condition": condition,
                    "condition_type": "unsteered" if shift == 0 else "vector",
                    "params": {},
                    "task": "close_drawer",
                    "style": "",
                    "episode": i,
                    "seed": i,
                    "success": True,
                    "error": None,
                    "metrics": metrics,
                    "eef_positions": [[0, 0, 0], [0.01, 0, 0]],
                    "actions": [[0.0] * 7],
                }
            )
    family = TestFamily(metrics=("drawer_opened",), baselines=("unsteered",), correction="holm")
    summary = summarize_experiment(episodes, family=family)
    (compared,) = summary["comparisons"]
    by_hand = np.mean([0.05 + 0.001 * i for i in range(12)])
    assert compared["drawer_opened"]["mean_difference"] == pytest.approx(by_hand)
    assert compared["drawer_opened"]["p_adjusted"] < 0.05 and summary["family"]["tests"] == 1
    for e in episodes:
        del e["metrics"]["drawer_opened"]
    assert summarize_experiment(episodes, family=family)["family"]["untestable"] == 1
