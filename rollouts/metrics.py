"""Per-episode motion metrics and the statistics used to summarise them.

Displacement per step is measured on the end effector's actual path (||p_{t+1} - p_t||), which is
what a person watching the robot sees; Häon et al.'s action-space proxy (mean |a[:3]|) is reported
beside it. Success is summarised with a 95 % Wilson interval, means with a seeded bootstrap.
Paired comparisons report what small samples support and n/a (with the reason) for the rest:
the t-test, d_z and the bootstrap interval need two pairs whose differences vary; the Wilcoxon
signed-rank test uses its exact null distribution (ties included) up to 200 nonzero pairs.

Every comparison also states its minimum detectable effect (MDE) at 80 % power, two-sided
alpha 0.05, for its N: what a null result could have found (:data:`MDE_METHODS`).
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

from rollouts.multiple_tests import TestFamily, apply_family, interval_excludes_zero, test_p_value

#: The end effector's position axes (its per-axis displacement metrics).
POSITION_AXES = ("x", "y", "z")


def episode_metrics(eef_positions: np.ndarray, actions: np.ndarray) -> dict[str, float]:
    """eef_positions (T+1, 3): before the first action and after each; actions (T, 7)."""
    eef_positions = np.asarray(eef_positions, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64).reshape(-1, 7)
    steps = np.diff(eef_positions, axis=0)
    metrics = {
        "length": int(len(actions)),
        "displacement_per_step": _mean(np.linalg.norm(steps, axis=1)),
        "action_norm_per_step": _mean(np.linalg.norm(actions[:, :3], axis=1)),
        "peak_height": float(eef_positions[:, 2].max()),
        "min_height": float(eef_positions[:, 2].min()),
        "path_length": float(np.linalg.norm(steps, axis=1).sum()),
    }
    for i, axis in enumerate(POSITION_AXES):
        metrics[f"displacement_{axis}_per_step"] = _mean(np.abs(steps[:, i]))
    metrics["net_vertical"] = float(eef_positions[-1, 2] - eef_positions[0, 2])
    carry = carry_peak_height(eef_positions, actions)
    metrics["peak_carry_height"] = carry if math.isfinite(carry) else None  # null: nothing carried (NaN != NaN)
    return metrics


#: A commanded gripper value above this closes, below minus this opens (LIBERO: -1 open, +1 closed;
#: the policy's decoded values sit near those, the expert's half-open approach is 0).
GRIP_THRESHOLD = 0.5


def grasp_window(actions: np.ndarray) -> tuple[int, int] | None:
    """(the first step that closes the gripper after an open one, the next opening or the end); None
    when the episode never closes after opening (tasks run with a closed gripper throughout, or a
    grasp never tried)."""
    grip = np.asarray(actions, dtype=np.float64).reshape(-1, 7)[:, 6]
    steps = np.arange(len(grip))
    opened = np.flatnonzero(grip < -GRIP_THRESHOLD)
    closes = np.flatnonzero((grip > GRIP_THRESHOLD) & (steps > opened[0])) if len(opened) else opened
    if not len(closes):
        return None
    reopened = np.flatnonzero((grip < -GRIP_THRESHOLD) & (steps > closes[0]))
    return int(closes[0]), int(reopened[0]) if len(reopened) else len(grip)


def carry_peak_height(eef_positions: np.ndarray, actions: np.ndarray) -> float:
    """Highest end-effector z while carrying (:func:`grasp_window`); NaN when nothing is grasped.
    ``peak_height`` is the episode maximum, which includes the start pose; this is the transport's
    peak."""
    window = grasp_window(actions)
    if window is None:
        return math.nan
    close, end = window
    return float(np.asarray(eef_positions, dtype=np.float64)[close + 1 : end + 1, 2].max())


def grasp_onset(actions: np.ndarray) -> float:
    """When the grasp closes, as a share of the episode's steps (0: at once, 1: at its end), so that
    a faster or slower episode that grasps at the same point of its task reads the same; NaN when
    nothing is grasped (:func:`grasp_window`)."""
    window = grasp_window(actions)
    length = len(np.asarray(actions).reshape(-1, 7))
    return math.nan if window is None or length == 0 else window[0] / length


def episode_carry_peak(episode: dict) -> float:
    """An episode record's carry peak: its metric, else recomputed from its path and actions (runs
    recorded before the metric existed), else NaN."""
    metrics = episode.get("metrics", {})
    if "peak_carry_height" in metrics:
        value = metrics["peak_carry_height"]
        return math.nan if value is None else float(value)
    if "eef_positions" in episode and "actions" in episode:
        return carry_peak_height(episode["eef_positions"], episode["actions"])
    return math.nan


#: What the task concepts move over an episode, from its scene read-outs at the start and the end
#: (``TabletopEnv.scene_readout``): the drawer opened (m), the knob turned towards on (rad), and the
#: bowl's final place in front of the plate (m; negative: behind).
SCENE_METRICS = ("drawer_opened", "knob_turned", "bowl_front_of_plate")


def scene_metrics(start: Mapping[str, float], end: Mapping[str, float]) -> dict[str, float]:
    """:data:`SCENE_METRICS` from an episode's first and last scene read-outs (opening slides the
    drawer towards negative positions)."""
    return {
        "drawer_opened": round(float(start["drawer_slide"]) - float(end["drawer_slide"]), 6),
        "knob_turned": round(float(end["knob_angle"]) - float(start["knob_angle"]), 6),
        "bowl_front_of_plate": float(end["bowl_front_of_plate"]),
    }


def episode_value(episode: dict, metric: str) -> float:
    """An episode record's ``metric`` (the carry peak also for runs recorded before it existed); NaN
    where the record has none (a metric recorded after the run, or nothing carried)."""
    if metric == "peak_carry_height":
        return episode_carry_peak(episode)
    value = (episode.get("metrics") or {}).get(metric)
    return math.nan if value is None else float(value)


def _mean(values: np.ndarray) -> float:
    return float(values.mean()) if len(values) else 0.0


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval for a binomial proportion (well behaved at 0 % and 100 %)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def bootstrap_mean_ci(
    values: Sequence[float], seed: int = 0, resamples: int = 2000, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean; (nan, nan) for fewer than two values, whose
    every resample is the same (an interval of zero width would read as certainty)."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) < 2:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(resamples, len(values)))].mean(axis=1)
    tail = (1 - level) / 2
    return float(np.quantile(means, tail)), float(np.quantile(means, 1 - tail))


def summarize(episodes: Sequence[dict], seed: int = 0) -> dict:
    """Success with a Wilson interval and bootstrap means; crashed episodes are counted apart."""
    finished = [e for e in episodes if e.get("error") is None]
    successes = sum(bool(e["success"]) for e in finished)
    summary: dict = {
        "episodes": len(episodes),
        "errors": len(episodes) - len(finished),
        "successes": successes,
        "success_rate": successes / len(finished) if finished else math.nan,
        "success_ci95": wilson_interval(successes, len(finished)),
    }
    for key in ("displacement_per_step", "action_norm_per_step", "peak_height", "length", "peak_carry_height"):
        # peak_carry_height is null where nothing was carried: its mean is over the episodes that carried
        values = [e["metrics"][key] for e in finished if e["metrics"].get(key) is not None]
        summary[key] = float(np.mean(values)) if values else math.nan
        summary[f"{key}_ci95"] = bootstrap_mean_ci(values, seed)
    return summary


# ----- paired comparisons between conditions (episode i of each condition shares its seed) --------
ALPHA = 0.05  # the level every "significant" flag and report colour uses
EXACT_WILCOXON_MAX_N = 200  # above this many nonzero differences, the normal approximation
POWER = 0.80  # the power every minimum detectable effect is stated at
#: How each minimum detectable effect is computed (summary.json carries this under "power").
MDE_METHODS = {
    "displacement": "paired t-test, two-sided alpha 0.05, power 0.80: the true mean paired difference whose "
    "noncentral-t power (df N-1, noncentrality delta*sqrt(N)/SD) is 0.80, with SD the "
    "observed standard deviation of the N paired differences; relative: over the control mean",
    "success": "two-proportion test, two-sided alpha 0.05, power 0.80, N episodes per condition, by the "
    "arcsine (Cohen's h) normal approximation at the control's observed success rate: the "
    "smallest rise and fall of the success rate it detects (None where the rate cannot move "
    "that way). Conservative for paired seeds, whose outcomes correlate positively",
}


def paired_mde(sd: float, n: int, alpha: float = ALPHA, power: float = POWER) -> float:
    """Minimum detectable mean paired difference of a two-sided paired t-test at ``alpha`` with
    ``power``, for ``n`` pairs whose differences have standard deviation ``sd``: the delta whose
    exact power under the noncentral t distribution (df n-1, noncentrality delta*sqrt(n)/sd) is
    ``power``. nan for n < 2 or an SD that is not positive and finite."""
    from scipy import optimize, stats

    if n < 2 or not finite(sd) or sd <= 0:
        return math.nan
    df = n - 1
    critical = float(stats.t.ppf(1 - alpha / 2, df))

    def shortfall(noncentrality: float) -> float:
        upper = float(stats.nct.sf(critical, df, noncentrality))
        lower = float(stats.nct.sf(critical, df, -noncentrality))  # P(T < -c), by symmetry
        return upper + (lower if math.isfinite(lower) else 0.0) - power  # scipy's far tail can read nan

    high = 2 * (critical + float(stats.norm.ppf(power))) + 1
    while shortfall(high) < 0:  # df 1 has heavy tails: widen the bracket until it holds
        high *= 2
    return float(optimize.brentq(shortfall, 0.0, high, xtol=1e-10)) * sd / math.sqrt(n)


def proportion_mde(
    p_control: float, n: int, alpha: float = ALPHA, power: float = POWER
) -> tuple[float | None, float | None]:
    """(rise, fall): the smallest increase and decrease of a success rate ``p_control`` that a
    two-sided two-proportion test with ``n`` per group detects at ``power`` (arcsine / Cohen's h
    normal approximation: ``2 asin sqrt(p1) - 2 asin sqrt(p0) = (z_{1-alpha/2} + z_power) sqrt(2/n)``).
    None for a direction the rate cannot move that far (past 0 or 1); (None, None) for n < 1."""
    from scipy import stats

    if n < 1 or not finite(p_control):
        return None, None
    h = float(stats.norm.ppf(1 - alpha / 2) + stats.norm.ppf(power)) * math.sqrt(2.0 / n)
    phi = math.asin(math.sqrt(min(max(p_control, 0.0), 1.0)))
    up, down = phi + h / 2, phi - h / 2
    rise = math.sin(up) ** 2 - p_control if up <= math.pi / 2 else None
    fall = p_control - math.sin(down) ** 2 if down >= 0 else None
    return rise, fall


def cluster_bootstrap_mean_ci(
    values: Sequence[float], clusters: Sequence[Any], seed: int = 0, resamples: int = 2000, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap interval of the pooled mean, resampling whole clusters (e.g. the demos
    a set of steps came from) with replacement; each resample's mean is its steps' pooled mean.

    Steps of one demo are not independent; resampling them as if they were gives intervals as
    narrow as the number of steps allows, not as the number of demos does. Fewer than two
    clusters give (nan, nan): nothing varies between resamples."""
    values = np.asarray(values, dtype=np.float64)
    return cluster_bootstrap_ratio_ci(values, np.ones_like(values), clusters, seed, resamples, level)


def cluster_bootstrap_ratio_ci(
    numerators: Sequence[float],
    denominators: Sequence[float],
    clusters: Sequence[Any],
    seed: int = 0,
    resamples: int = 2000,
    level: float = 0.95,
) -> tuple[float, float]:
    """Percentile bootstrap interval of a pooled ratio ``sum(numerators) / sum(denominators)``,
    resampling whole clusters with replacement (the pooled mean is the ratio with denominators
    of one). Fewer than two clusters give (nan, nan); so does a resample whose denominators sum
    to zero (then the interval is undefined, not infinite)."""
    num = np.asarray(numerators, dtype=np.float64)
    den = np.asarray(denominators, dtype=np.float64)
    labels = np.asarray(list(clusters), dtype=object)
    if not len(labels) == len(num) == len(den):
        raise ValueError(f"values and clusters must have equal length, got {len(num)}, {len(den)} and {len(labels)}")
    _, index = np.unique(labels.astype(str), return_inverse=True)
    groups = int(index.max()) + 1 if len(index) else 0
    if groups < 2:
        return (math.nan, math.nan)
    sums = np.bincount(index, weights=num, minlength=groups)
    counts = np.bincount(index, weights=den, minlength=groups)
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, groups, size=(resamples, groups))
    totals = counts[draws].sum(axis=1)
    if np.any(totals == 0):
        return (math.nan, math.nan)
    ratios = sums[draws].sum(axis=1) / totals
    tail = (1 - level) / 2
    return float(np.quantile(ratios, tail)), float(np.quantile(ratios, 1 - tail))


def _all_equal(values: np.ndarray) -> bool:
    """True when the values do not vary beyond rounding (relative 1e-9 of their largest magnitude):
    e.g. differences 0.2 and 0.19999999999999998 are one value, not a variance of 1e-34."""
    if len(values) == 0:
        return True
    return float(np.ptp(values)) <= 1e-9 * float(np.abs(values).max())


def wilcoxon_signed_rank(differences: Sequence[float]) -> dict:
    """Two-sided Wilcoxon signed-rank test of paired differences, exact wherever it can be.

    Zero differences are dropped (Wilcoxon's convention; their count is reported). Without ties
    among the |differences|, scipy's exact null distribution (``method='exact'``). With ties,
    scipy's exact method is not exact (it assumes distinct ranks), so the exact conditional null
    of the mid-rank statistic is computed here: every sign flip is equally likely under H0, and
    the distribution of the positive-rank sum is convolved rank by rank (doubled mid-ranks are
    integers). Above ``EXACT_WILCOXON_MAX_N`` nonzero differences, scipy's normal approximation
    (with its tie correction). ``p`` is nan, with ``reason``, when no difference is nonzero."""
    from scipy import stats

    d = np.asarray(differences, dtype=np.float64)
    nonzero = d[d != 0]
    n = len(nonzero)
    out: dict[str, Any] = {
        "nonzero": n,
        "zeros": int(len(d) - n),
        "statistic": math.nan,
        "p": math.nan,
        "method": None,
        "min_attainable_p": min(1.0, 2.0 ** (1 - n)) if n else math.nan,
        "reason": None,
    }
    if n == 0:
        out["reason"] = f"all {len(d)} differences are zero" if len(d) else "no pairs"
        return out
    ranks = stats.rankdata(np.abs(nonzero))
    ties = len(np.unique(ranks)) < n
    out["statistic"] = float(ranks[nonzero > 0].sum())  # W+, the sum of positive ranks
    if n > EXACT_WILCOXON_MAX_N:
        out["p"] = float(stats.wilcoxon(nonzero, method="asymptotic").pvalue)
        out["method"] = "normal approximation"
        return out
    if not ties:
        out["p"] = float(stats.wilcoxon(nonzero, method="exact").pvalue)
        out["method"] = "exact"
        return out
    doubled = np.rint(2 * ranks).astype(np.int64)  # mid-ranks are multiples of 1/2
    null = np.zeros(int(doubled.sum()) + 1)
    null[0] = 1.0
    for w in doubled:  # P(sum) after adding rank w with prob 1/2
        shifted = np.zeros_like(null)
        shifted[w:] = null[:-w]
        null = 0.5 * null + 0.5 * shifted
    observed = int(doubled[nonzero > 0].sum())
    lower, upper = float(null[: observed + 1].sum()), float(null[observed:].sum())
    out["p"] = min(1.0, 2 * min(lower, upper))
    out["method"] = "exact (ties: mid-ranks, conditional)"
    return out


def paired_comparison(treated: Sequence[float], control: Sequence[float], seed: int = 0, resamples: int = 2000) -> dict:
    """Mean difference with a bootstrap interval over pairs, paired t and Wilcoxon p, Cohen's d_z.

    A statistic that the data cannot support is nan, and ``unavailable[key]`` says why: the t-test,
    d_z and the bootstrap interval need at least two pairs whose differences vary (with one pair
    or zero variance they would read as p = 0, d_z = inf and an interval of zero width); the
    Wilcoxon test needs a nonzero difference (:func:`wilcoxon_signed_rank`, exact at small n).
    ``test`` names the test behind ``significant``: the paired t-test where it is defined, else
    the Wilcoxon test; ``significant`` is true only when that test's p < ALPHA and the interval
    is defined and excludes zero (see :func:`supports_difference`)."""
    from scipy import stats

    t, c = np.asarray(treated, dtype=np.float64), np.asarray(control, dtype=np.float64)
    if t.shape != c.shape:
        raise ValueError(f"paired samples must have equal length, got {len(t)} and {len(c)}")
    diff = t - c
    n = len(diff)
    mean_diff = float(diff.mean()) if n else math.nan
    result: dict[str, Any] = {
        "n": n,
        "mean_treated": _mean(t),
        "mean_control": _mean(c),
        "mean_difference": mean_diff,
        "relative_difference": mean_diff / _mean(c) if n and _mean(c) != 0 else math.nan,
    }
    unavailable: dict[str, str] = {}
    if n < 2:
        why = f"{n} pair{'' if n == 1 else 's'}: needs at least 2"
    elif _all_equal(diff):
        why = f"zero variance: all {n} differences equal {diff[0]:.6g}"
    else:
        why = None
    if why is None:
        sd = float(diff.std(ddof=1))
        result["difference_ci95"] = bootstrap_mean_ci(diff, seed, resamples)
        result["cohens_dz"] = mean_diff / sd
        result["p_paired_t"] = float(stats.ttest_rel(t, c).pvalue)
        result["mde80"] = paired_mde(sd, n)
        control_mean = _mean(c)
        result["mde80_relative"] = result["mde80"] / abs(control_mean) if control_mean != 0 else math.nan
    else:
        result["difference_ci95"] = (math.nan, math.nan)
        result["cohens_dz"] = result["p_paired_t"] = math.nan
        result["mde80"] = result["mde80_relative"] = math.nan
        unavailable.update({"difference_ci95": why, "cohens_dz": why, "p_paired_t": why, "mde80": why})
    wilcoxon = wilcoxon_signed_rank(diff)
    result["p_wilcoxon"] = wilcoxon["p"]
    result["wilcoxon"] = {k: wilcoxon[k] for k in ("method", "statistic", "nonzero", "zeros", "min_attainable_p")}
    if wilcoxon["reason"]:
        unavailable["p_wilcoxon"] = wilcoxon["reason"]
    result["test"] = (
        "paired_t"
        if not math.isnan(result["p_paired_t"])
        else "wilcoxon"
        if not math.isnan(result["p_wilcoxon"])
        else None
    )
    result["unavailable"] = unavailable
    result["significant"] = supports_difference(result)
    return result


def supports_difference(comparison: dict, alpha: float = ALPHA) -> bool:
    """True when a paired comparison's stated test and its interval both support a difference:
    the test named by ``test`` gives p < alpha, and the interval is defined and excludes zero."""
    p = test_p_value(comparison, "displacement_per_step")  # any paired measure: the test it names
    return finite(p) and p < alpha and interval_excludes_zero(comparison)


def finite(value: Any) -> bool:
    """A real number that is not NaN or infinite (statistics the data could not give are NaN)."""
    return isinstance(value, (int, float)) and math.isfinite(value)


def mcnemar_exact(treated: Sequence[bool], control: Sequence[bool]) -> dict:
    """Paired success: exact McNemar test on the discordant pairs."""
    from scipy import stats

    t, c = np.asarray(treated, dtype=bool), np.asarray(control, dtype=bool)
    gained, lost = int((t & ~c).sum()), int((~t & c).sum())
    p = float(stats.binomtest(gained, gained + lost, 0.5).pvalue) if gained + lost else 1.0
    rise, fall = proportion_mde(float(c.mean()) if len(c) else math.nan, len(c))
    return {
        "n": len(t),
        "success_treated": float(t.mean()) if len(t) else math.nan,
        "success_control": float(c.mean()) if len(c) else math.nan,
        "gained": gained,
        "lost": lost,
        "p_mcnemar": p,
        "mde80_rise": rise,
        "mde80_fall": fall,
    }


def length_controlled_displacement(positions_a: np.ndarray, positions_b: np.ndarray) -> tuple[float, float]:
    """Displacement per step of both episodes over their common length only.

    A slower policy that runs longer accumulates more steps of slow motion; comparing the two over
    the shorter episode's steps removes that length effect (the reproduction in anchors.md).
    """
    steps = min(len(positions_a), len(positions_b)) - 1
    if steps < 1:
        return 0.0, 0.0
    per_step = lambda p: float(np.linalg.norm(np.diff(np.asarray(p)[: steps + 1], axis=0), axis=1).mean())  # noqa: E731
    return per_step(positions_a), per_step(positions_b)


# ----- experiment summaries ---------------------------------------------------------------------
_MATCH_KEYS = ("clusters", "alpha", "size", "positions", "phase")
_MATCH_DEFAULTS = {"positions": "all", "phase": "every_step"}


def matched_random_controls(points: Mapping[str, tuple[str, str, Mapping[str, Any]]]) -> dict[str, list[str]]:
    """{neurons point id: [ids of the random_neurons points that are its matched control]}.

    ``points``: {point id: (condition name, condition type, params)}. A random point with
    ``matched_to: X`` controls the points of neurons condition X with its alpha and size; one
    without ``matched_to`` controls every neurons point with the same clusters file, alpha, size,
    positions and phase (the random set then has that file's per-layer counts). Every neurons
    point is listed, with [] where the run has no matched control. More than one id means the
    match is ambiguous (``steering.experiment.validation`` refuses such specs)."""

    def key(params: Mapping[str, Any]) -> tuple:
        return tuple(params.get(k, _MATCH_DEFAULTS.get(k)) for k in _MATCH_KEYS)

    out: dict[str, list[str]] = {}
    for point, (name, kind, params) in points.items():
        if kind != "neurons":
            continue
        out[point] = []
        for other, (_, other_kind, other_params) in points.items():
            if other_kind != "random_neurons":
                continue
            target = other_params.get("matched_to")
            if target is not None:
                matched = target == name and all(other_params.get(k) == params.get(k) for k in ("alpha", "size"))
            else:
                matched = key(other_params) == key(params)
            if matched:
                out[point].append(other)
    return out


def summarize_experiment(episodes: Sequence[dict], seed: int = 0, family: TestFamily | None = None) -> dict:
    """Per-condition statistics, per-task breakdowns, and paired comparisons of every condition
    against `unsteered` and of every neurons condition against its matched random-neuron control
    (same per-layer counts, alpha and size; :func:`matched_random_controls`). Each comparison's
    ``baseline_kind`` is "unsteered" or "matched_random"; each neurons condition lists its
    ``matched_controls`` (empty: none in this run). The tests of ``family`` (default: every
    comparison's displacement and success, Holm) get adjusted p-values; ``family`` records it."""
    by_point: dict[str, list[dict]] = {}
    for e in sorted(episodes, key=_episode_order):  # arrival order (workers, batches) must not move a bootstrap
        by_point.setdefault(e["condition"], []).append(e)
    controls = matched_random_controls(
        {
            p: (eps[0].get("condition_name", p.split("@")[0]), eps[0]["condition_type"], eps[0]["params"])
            for p, eps in by_point.items()
        }
    )
    conditions = {}
    for point, eps in by_point.items():
        tasks = sorted({e["task"] for e in eps})
        conditions[point] = {
            "type": eps[0]["condition_type"],
            "params": eps[0]["params"],
            **summarize(eps, seed),
            "per_task": {t: summarize([e for e in eps if e["task"] == t], seed) for t in tasks},
        }
        if point in controls:
            conditions[point]["matched_controls"] = controls[point]
    comparisons = []
    for point, eps in by_point.items():
        if point != "unsteered" and "unsteered" in by_point:
            comparisons.append(
                {**_compare(point, "unsteered", eps, by_point["unsteered"], seed), "baseline_kind": "unsteered"}
            )
        for baseline in controls.get(point, []):
            comparisons.append(
                {**_compare(point, baseline, eps, by_point[baseline], seed), "baseline_kind": "matched_random"}
            )
    return {
        "conditions": conditions,
        "comparisons": comparisons,
        "family": apply_family(comparisons, family or TestFamily()),
        "power": {"level": POWER, "alpha": ALPHA, "methods": dict(MDE_METHODS)},
    }


def _episode_order(episode: dict) -> tuple:
    return episode["condition"], episode["task"], episode["style"], episode["episode"]


def _compare(point: str, baseline: str, treated: list[dict], control: list[dict], seed: int) -> dict:
    key = lambda e: (e["task"], e["style"], e["episode"])  # noqa: E731
    control_by_key = {key(e): e for e in control if e.get("error") is None}
    pairs = [(e, control_by_key[key(e)]) for e in treated if e.get("error") is None and key(e) in control_by_key]
    disp = [(a["metrics"]["displacement_per_step"], b["metrics"]["displacement_per_step"]) for a, b in pairs]
    controlled = [
        length_controlled_displacement(np.array(a["eef_positions"]), np.array(b["eef_positions"])) for a, b in pairs
    ]
    result = {"condition": point, "baseline": baseline, "pairs": len(pairs)}
    if pairs:
        result["displacement_per_step"] = paired_comparison(*zip(*disp), seed=seed)
        result["displacement_length_controlled"] = paired_comparison(*zip(*controlled), seed=seed)
        result["vertical_per_step"] = paired_comparison(
            [a["metrics"]["displacement_z_per_step"] for a, _ in pairs],
            [b["metrics"]["displacement_z_per_step"] for _, b in pairs],
            seed=seed,
        )
        result["peak_height"] = paired_comparison(
            [a["metrics"]["peak_height"] for a, _ in pairs], [b["metrics"]["peak_height"] for _, b in pairs], seed=seed
        )
        carried = [
            (a, b)
            for a, b in ((episode_carry_peak(a), episode_carry_peak(b)) for a, b in pairs)
            if math.isfinite(a) and math.isfinite(b)
        ]
        result["peak_carry_height"] = paired_comparison(*zip(*carried), seed=seed) if carried else None
        for name in SCENE_METRICS:  # runs recorded before the scene read-outs have none
            scene = [(a["metrics"].get(name), b["metrics"].get(name)) for a, b in pairs]
            scene = [(x, y) for x, y in scene if x is not None and y is not None]
            result[name] = paired_comparison(*zip(*scene), seed=seed) if scene else None
        result["success"] = mcnemar_exact([a["success"] for a, _ in pairs], [b["success"] for _, b in pairs])
    return result
