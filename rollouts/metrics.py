"""Per-episode motion metrics and the statistics used to summarise them.

Displacement per step is measured on the end effector's actual path (||p_{t+1} - p_t||), which is
what a person watching the robot sees; Häon et al.'s action-space proxy (mean |a[:3]|) is reported
beside it. Success is summarised with a 95 % Wilson interval, means with a seeded bootstrap.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

AXES = ("x", "y", "z")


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
    for i, axis in enumerate(AXES):
        metrics[f"displacement_{axis}_per_step"] = _mean(np.abs(steps[:, i]))
    metrics["net_vertical"] = float(eef_positions[-1, 2] - eef_positions[0, 2])
    return metrics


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


def bootstrap_mean_ci(values: Sequence[float], seed: int = 0, resamples: int = 2000,
                      level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) == 0:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(resamples, len(values)))].mean(axis=1)
    tail = (1 - level) / 2
    return float(np.quantile(means, tail)), float(np.quantile(means, 1 - tail))


def summarize(episodes: Sequence[dict], seed: int = 0) -> dict:
    """Success with a Wilson interval and bootstrap means; crashed episodes are counted apart."""
    finished = [e for e in episodes if e.get("error") is None]
    successes = sum(bool(e["success"]) for e in finished)
    summary: dict = {"episodes": len(episodes), "errors": len(episodes) - len(finished),
                     "successes": successes,
                     "success_rate": successes / len(finished) if finished else math.nan,
                     "success_ci95": wilson_interval(successes, len(finished))}
    for key in ("displacement_per_step", "action_norm_per_step", "peak_height", "length"):
        values = [e["metrics"][key] for e in finished]
        summary[key] = float(np.mean(values)) if values else math.nan
        summary[f"{key}_ci95"] = bootstrap_mean_ci(values, seed)
    return summary


# ----- paired comparisons between conditions (episode i of each condition shares its seed) --------
def paired_comparison(treated: Sequence[float], control: Sequence[float], seed: int = 0,
                      resamples: int = 2000) -> dict:
    """Mean difference with a bootstrap interval over pairs, paired t and Wilcoxon p, Cohen's d_z."""
    from scipy import stats

    t, c = np.asarray(treated, dtype=np.float64), np.asarray(control, dtype=np.float64)
    if t.shape != c.shape:
        raise ValueError(f"paired samples must have equal length, got {len(t)} and {len(c)}")
    diff = t - c
    n = len(diff)
    result = {"n": n, "mean_treated": _mean(t), "mean_control": _mean(c), "mean_difference": _mean(diff),
              "relative_difference": _mean(diff) / _mean(c) if n and _mean(c) != 0 else math.nan,
              "difference_ci95": bootstrap_mean_ci(diff, seed, resamples)}
    sd = float(diff.std(ddof=1)) if n > 1 else 0.0
    result["cohens_dz"] = _mean(diff) / sd if sd > 0 else (0.0 if _mean(diff) == 0 else math.inf)
    if n > 1 and sd > 0:
        result["p_paired_t"] = float(stats.ttest_rel(t, c).pvalue)
        result["p_wilcoxon"] = float(stats.wilcoxon(diff).pvalue) if np.any(diff != 0) else 1.0
    else:
        result["p_paired_t"] = result["p_wilcoxon"] = 1.0 if _mean(diff) == 0 else 0.0
    return result


def mcnemar_exact(treated: Sequence[bool], control: Sequence[bool]) -> dict:
    """Paired success: exact McNemar test on the discordant pairs."""
    from scipy import stats

    t, c = np.asarray(treated, dtype=bool), np.asarray(control, dtype=bool)
    gained, lost = int((t & ~c).sum()), int((~t & c).sum())
    p = float(stats.binomtest(gained, gained + lost, 0.5).pvalue) if gained + lost else 1.0
    return {"n": len(t), "success_treated": float(t.mean()) if len(t) else math.nan,
            "success_control": float(c.mean()) if len(c) else math.nan,
            "gained": gained, "lost": lost, "p_mcnemar": p}


def length_controlled_displacement(positions_a: np.ndarray, positions_b: np.ndarray) -> tuple[float, float]:
    """Displacement per step of both episodes over their common length only.

    A slower policy that runs longer accumulates more steps of slow motion; comparing the two over
    the shorter episode's steps removes that length effect (the reproduction in anchors.md).
    """
    steps = min(len(positions_a), len(positions_b)) - 1
    if steps < 1:
        return 0.0, 0.0
    per_step = lambda p: float(np.linalg.norm(np.diff(np.asarray(p)[:steps + 1], axis=0), axis=1).mean())  # noqa: E731
    return per_step(positions_a), per_step(positions_b)


# ----- experiment summaries ---------------------------------------------------------------------
def summarize_experiment(episodes: Sequence[dict], seed: int = 0) -> dict:
    """Per-condition statistics, per-task breakdowns, and paired comparisons of every condition
    against `unsteered` and against its matched random-neuron control (same alpha and size)."""
    by_point: dict[str, list[dict]] = {}
    for e in episodes:
        by_point.setdefault(e["condition"], []).append(e)
    conditions = {}
    for point, eps in by_point.items():
        tasks = sorted({e["task"] for e in eps})
        conditions[point] = {"type": eps[0]["condition_type"], "params": eps[0]["params"],
                             **summarize(eps, seed),
                             "per_task": {t: summarize([e for e in eps if e["task"] == t], seed) for t in tasks}}
    comparisons = []
    for point, eps in by_point.items():
        for baseline in _baselines(point, eps[0], by_point):
            comparisons.append(_compare(point, baseline, eps, by_point[baseline], seed))
    return {"conditions": conditions, "comparisons": comparisons}


def _baselines(point: str, first: dict, by_point: dict[str, list[dict]]) -> list[str]:
    out = []
    if point != "unsteered" and "unsteered" in by_point:
        out.append("unsteered")
    if first["condition_type"] == "neurons":
        wanted = {k: first["params"].get(k) for k in ("alpha", "size")}
        for other, eps in by_point.items():
            if eps[0]["condition_type"] == "random_neurons" and all(
                    eps[0]["params"].get(k) == v for k, v in wanted.items()):
                out.append(other)
    return out


def _compare(point: str, baseline: str, treated: list[dict], control: list[dict], seed: int) -> dict:
    key = lambda e: (e["task"], e["style"], e["episode"])  # noqa: E731
    control_by_key = {key(e): e for e in control if e.get("error") is None}
    pairs = [(e, control_by_key[key(e)]) for e in treated if e.get("error") is None and key(e) in control_by_key]
    disp = [(a["metrics"]["displacement_per_step"], b["metrics"]["displacement_per_step"]) for a, b in pairs]
    controlled = [length_controlled_displacement(np.array(a["eef_positions"]), np.array(b["eef_positions"]))
                  for a, b in pairs]
    result = {"condition": point, "baseline": baseline, "pairs": len(pairs)}
    if pairs:
        result["displacement_per_step"] = paired_comparison(*zip(*disp), seed=seed)
        result["displacement_length_controlled"] = paired_comparison(*zip(*controlled), seed=seed)
        result["vertical_per_step"] = paired_comparison(
            [a["metrics"]["displacement_z_per_step"] for a, _ in pairs],
            [b["metrics"]["displacement_z_per_step"] for _, b in pairs], seed=seed)
        result["success"] = mcnemar_exact([a["success"] for a, _ in pairs], [b["success"] for _, b in pairs])
    return result
