"""A family of tests declared before a run, and the correction applied across it.

An experiment compares many points (conditions x alphas) against baselines on several measures; at
level 0.05 each, one in twenty true nulls reads as a finding. A :class:`TestFamily` names which
comparisons form the family (their measures and baseline kinds) and how their p-values are
corrected together: Holm's step-down method (controls the family-wise error rate, valid under any
dependence) or Benjamini-Hochberg (the false discovery rate, for independent or positively dependent
tests). A test the data could not give (p is NaN) stays in the family with p = 1: it was declared,
so it still counts towards the number of tests.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

#: correction -> what it controls, as reports name it
CORRECTIONS = {
    "holm": "Holm step-down (family-wise error rate)",
    "bh": "Benjamini-Hochberg (false discovery rate)",
    "none": "no correction (each test at its own level)",
}
#: The measures a family can hold: the paired comparisons of an experiment summary, and success (McNemar).
FAMILY_METRICS = (
    "displacement_per_step",
    "displacement_length_controlled",
    "vertical_per_step",
    "peak_height",
    "peak_carry_height",
    "drawer_opened",  # the scene read-outs' measures (rollouts.metrics.SCENE_METRICS)
    "knob_turned",
    "bowl_front_of_plate",
    "success",
)
#: What a comparison is against: unsteered on the same seeds, or a neuron set's matched random control.
BASELINE_KINDS = ("unsteered", "matched_random")


@dataclass(frozen=True)
class TestFamily:
    """The tests corrected together: every comparison against a baseline of ``baselines`` kinds, on
    each measure of ``metrics``. ``declared``: False for the default family (a spec without one)."""

    __test__ = False  # not a pytest class

    metrics: tuple[str, ...] = ("displacement_per_step", "success")
    baselines: tuple[str, ...] = BASELINE_KINDS
    correction: str = "holm"
    alpha: float = 0.05
    declared: bool = False

    def describe(self) -> str:
        return CORRECTIONS[self.correction]


@dataclass
class FamilyResult:
    """What a summary records of its family: the declaration, how many tests it held, how many rejected."""

    correction: str
    description: str
    alpha: float
    metrics: list[str]
    baselines: list[str]
    declared: bool
    tests: int
    rejected: int
    untestable: int = 0
    notes: list[str] = field(default_factory=list)


def family_from_mapping(raw: dict[str, Any] | None) -> TestFamily:
    """A TestFamily from a spec's (already validated) ``family`` mapping; the default when None."""
    if raw is None:
        return TestFamily()
    default = TestFamily()
    return TestFamily(
        metrics=tuple(raw.get("metrics", default.metrics)),
        baselines=tuple(raw.get("baselines", default.baselines)),
        correction=str(raw.get("correction", default.correction)),
        alpha=float(raw.get("alpha", default.alpha)),
        declared=True,
    )


def adjust_p_values(p_values: Sequence[float], correction: str) -> list[float]:
    """The adjusted p-values, in input order: a test is rejected at level alpha when its adjusted
    p < alpha. NaN (a test the data could not give) counts as p = 1."""
    if correction not in CORRECTIONS:
        raise ValueError(f"unknown correction {correction!r}; expected one of {', '.join(CORRECTIONS)}")
    ps = [float(p) if isinstance(p, (int, float)) and math.isfinite(p) else 1.0 for p in p_values]
    m = len(ps)
    if correction == "none" or m == 0:
        return ps
    order = sorted(range(m), key=ps.__getitem__)
    adjusted = [1.0] * m
    if correction == "holm":  # step down: the k-th smallest p times (m - k + 1), kept monotone
        running = 0.0
        for rank, i in enumerate(order):
            running = max(running, min(1.0, (m - rank) * ps[i]))
            adjusted[i] = running
    else:  # bh, step up: the k-th smallest p times m / k, kept monotone from the largest down
        running = 1.0
        for rank in reversed(range(m)):
            i = order[rank]
            running = min(running, ps[i] * m / (rank + 1))
            adjusted[i] = min(1.0, running)
    return adjusted


def test_p_value(result: dict, metric: str) -> float:
    """The p-value a comparison's measure is tested by: McNemar's for success, else the paired test
    the comparison names (paired t where defined, else Wilcoxon; summaries written before ``test``
    existed: t)."""
    if metric == "success":
        return result.get("p_mcnemar", math.nan)
    test = result.get("test", "paired_t")
    return {"paired_t": result.get("p_paired_t"), "wilcoxon": result.get("p_wilcoxon")}.get(test, math.nan)


def interval_excludes_zero(result: dict) -> bool:
    """Whether a paired comparison's bootstrap interval is defined and excludes zero."""
    low, high = result.get("difference_ci95") or (math.nan, math.nan)
    finite = all(isinstance(v, (int, float)) and math.isfinite(v) for v in (low, high))
    return finite and (low > 0 or high < 0)


def apply_family(comparisons: list[dict], family: TestFamily) -> dict:
    """Adds ``p_adjusted`` and ``significant_adjusted`` to every measure of ``comparisons`` that the
    family holds (in place) and returns what the summary records of the family (FamilyResult as a dict).
    A paired measure is significant after correction when its adjusted p < alpha and its (unadjusted)
    bootstrap interval excludes zero; success when its adjusted McNemar p < alpha."""
    members = [
        (comparison, metric)
        for comparison in comparisons
        if comparison.get("baseline_kind") in family.baselines
        for metric in family.metrics
    ]
    results = [comparison.get(metric) or {} for comparison, metric in members]
    adjusted = adjust_p_values([test_p_value(r, m) for r, (_, m) in zip(results, members)], family.correction)
    rejected = 0
    for result, (_, metric), p in zip(results, members, adjusted):
        if not result:
            continue  # the measure has no pairs (e.g. no episode carried the bowl): p = 1 in the family
        result["p_adjusted"] = p
        result["significant_adjusted"] = p < family.alpha and (metric == "success" or interval_excludes_zero(result))
        rejected += result["significant_adjusted"]
    out = FamilyResult(
        correction=family.correction,
        description=family.describe(),
        alpha=family.alpha,
        metrics=list(family.metrics),
        baselines=list(family.baselines),
        declared=family.declared,
        tests=len(members),
        rejected=int(rejected),
        untestable=sum(1 for r in results if not r),
    )
    if not family.declared:
        out.notes.append("default family: the spec declared none")
    return asdict(out)


def family_sentence(family: dict | None) -> str:
    """One sentence naming the correction a table's adjusted p-values used (for every report)."""
    if not family:
        return "No correction for multiple comparisons was applied (the summary predates test families)."
    declared = "declared in the spec" if family.get("declared") else "of the default family (the spec declared none)"
    return (
        f"Adjusted p (p_adj): {family['description']} across the {family['tests']} tests {declared}: "
        f"{', '.join(family['metrics'])} against {', '.join(family['baselines'])}, level {family['alpha']:g}; "
        f"{family['rejected']} rejected."
    )
