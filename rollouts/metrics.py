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
