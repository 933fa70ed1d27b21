"""The open-loop steering probe: token-cluster overrides replayed on logged demonstration steps.

The probe (:func:`probe_steer`) replays logged observations from a LIBERO-format file and compares
the actions a policy predicts unsteered, steered by a cluster at each alpha, and steered by a
random cluster with as many neurons per layer (seeded): mean |delta pos| per step (the norm of the
action's translation part a[:3]), per-axis means, their paired differences from unsteered, and
the action-bin histogram, with 95 % intervals from a cluster bootstrap over demos: the steps of one
demonstration are not independent, so whole demonstrations are resampled (fewer than two demos give no interval,
fewer than ``FEW_DEMOS`` a warning in probe.json and the table).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from interp.hooks import Phase, Positions
from interp.interventions import (
    ACTION_AXES,
    Intervention,
    NeuronOverride,
    action_bins,
    demonstration_steps,
    predict_actions,
)
from interp.protocol import VLAAdapter
from interp.token_space import NeuronCluster, check_cluster_model, random_like
from rollouts.metrics import cluster_bootstrap_mean_ci
from steering.entanglement import SmallSampleWarning
from vla_steer.errors import VlaSteerError
from vla_steer.files import provenance, write_json_atomic, write_text_atomic

PROBE_JSON, PROBE_TEXT = "probe.json", "probe.txt"
FEW_DEMOS = 10  # below this many demos, a percentile bootstrap over demos is a rough interval


# ---- statistics -----------------------------------------------------------------------------
def _mean_ci(values: np.ndarray, seed: int, demos: Sequence[str]) -> dict[str, Any]:
    low, high = cluster_bootstrap_mean_ci(values, demos, seed)
    return {"mean": float(np.mean(values)), "ci95": [low, high]}


def bootstrap_note(demos: Sequence[str]) -> dict[str, Any]:
    """How the probe's intervals were resampled, and a warning where too few demos back them."""
    n = len(set(demos))
    warning = None
    if n < 2:
        warning = f"{n} demo: no interval (resampling demos needs at least 2)"
    elif n < FEW_DEMOS:
        warning = (
            f"only {n} demos: the 95 % intervals resample {n} demos and are rough "
            "(a percentile bootstrap over so few demos tends to be too narrow)"
        )
    return {"unit": "demo", "demos": n, "steps": len(demos), "warning": warning}


def _histogram(tokens: np.ndarray | None) -> dict[str, dict[int, int]] | None:
    if tokens is None:
        return None
    out = {}
    for dim, axis in enumerate(ACTION_AXES[: tokens.shape[1]]):
        ids, counts = np.unique(tokens[:, dim], return_counts=True)
        out[axis] = {int(i): int(c) for i, c in zip(ids, counts)}
    return out


def _total_variation(a: np.ndarray, b: np.ndarray) -> float:
    """Mean over action dims of the total-variation distance between two token distributions."""
    distances = []
    for dim in range(a.shape[1]):
        ids = np.union1d(a[:, dim], b[:, dim])
        pa = np.array([(a[:, dim] == i).mean() for i in ids])
        pb = np.array([(b[:, dim] == i).mean() for i in ids])
        distances.append(0.5 * float(np.abs(pa - pb).sum()))
    return float(np.mean(distances))


def condition_stats(
    actions: np.ndarray,
    seed: int,
    base: np.ndarray | None = None,
    tokens: np.ndarray | None = None,
    base_tokens: np.ndarray | None = None,
    demos: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Translation norm and per-axis means with 95 % intervals from a bootstrap over ``demos`` (the
    demonstration each row came from; None: every row its own); against ``base``, paired differences."""
    demos = [str(i) for i in range(len(actions))] if demos is None else list(demos)
    norm = np.linalg.norm(actions[:, :3], axis=1)
    stats: dict[str, Any] = {
        "steps": int(len(actions)),
        "delta_pos_norm": _mean_ci(norm, seed, demos),
        "per_axis": {
            axis: _mean_ci(actions[:, i], seed, demos) for i, axis in enumerate(ACTION_AXES[: actions.shape[1]])
        },
        "token_histogram": _histogram(tokens),
    }
    if base is not None:
        base_norm = np.linalg.norm(base[:, :3], axis=1)
        stats["vs_unsteered"] = {
            "delta_pos_norm_change": _mean_ci(norm - base_norm, seed, demos),
            "relative_change": float(norm.mean() / base_norm.mean() - 1.0) if base_norm.mean() > 0 else None,
            "per_axis_change": {
                axis: _mean_ci(actions[:, i] - base[:, i], seed, demos)
                for i, axis in enumerate(ACTION_AXES[: actions.shape[1]])
            },
            "changed_steps": float(np.mean(np.any(actions != base, axis=1))),
            "token_tv_distance": _total_variation(tokens, base_tokens)
            if tokens is not None and base_tokens is not None
            else None,
        }
    return stats


# ---- the probe ------------------------------------------------------------------------------
@dataclass
class SteerProbeConfig:
    """Settings of the open-loop steering probe: the alphas, which logged steps, where overrides apply."""

    alphas: Sequence[float] = (6.0,)
    seed: int = 0
    stride: int = 1
    max_demos: int | None = None
    max_steps: int | None = None
    positions: Positions = "all"
    phase: Phase = "every_step"
    random_control: bool = True


@dataclass
class _Condition:
    name: str
    cluster: str
    alpha: float | None
    intervention: Intervention | None
    neurons: list[int] = field(default_factory=list)


def _conditions(clusters: Sequence[tuple[str, NeuronCluster]], config: SteerProbeConfig) -> list[_Condition]:
    conditions = [_Condition("unsteered", "-", None, None)]
    for label, cluster in clusters:
        control = random_like(cluster, config.seed) if config.random_control else None
        for alpha in config.alphas:
            conditions.append(
                _Condition(
                    f"{label}@{alpha:g}",
                    label,
                    float(alpha),
                    NeuronOverride.from_cluster(cluster, alpha, config.positions, config.phase),
                    cluster.flat_indices,
                )
            )
            if control is not None:
                conditions.append(
                    _Condition(
                        f"random({label})@{alpha:g}",
                        f"random({label})",
                        float(alpha),
                        NeuronOverride.from_cluster(control, alpha, config.positions, config.phase),
                        control.flat_indices,
                    )
                )
    return conditions


def probe_steer(
    adapter: VLAAdapter,
    clusters: Sequence[tuple[str, NeuronCluster]],
    demos: Path | str,
    out_dir: Path | str | None = None,
    config: SteerProbeConfig | None = None,
    progress: Callable[[], object] | None = None,
) -> dict[str, Any]:
    """Open-loop action shift of each (label, cluster) at each alpha, against unsteered and a random
    cluster of the same per-layer sizes. Writes ``probe.json`` and ``probe.txt`` to ``out_dir``."""
    config = config or SteerProbeConfig()
    for label, cluster in clusters:
        check_cluster_model(cluster, adapter, label)
    steps = demonstration_steps(demos, config.stride, config.max_demos, config.max_steps)
    if not steps:
        raise VlaSteerError(f"{demos}: no logged steps to probe (check --max-demos / --max-steps)")
    results: dict[str, Any] = {}
    base = base_tokens = None
    demo_of_step = [s.demo for s in steps]
    bootstrap = bootstrap_note(demo_of_step)
    if bootstrap["warning"]:
        import warnings

        warnings.warn(f"probe on {demos}: {bootstrap['warning']}", SmallSampleWarning, stacklevel=2)
    for condition in _conditions(clusters, config):
        actions = predict_actions(adapter, steps, condition.intervention, progress)
        tokens = action_bins(adapter, actions)
        if condition.intervention is None:
            base, base_tokens = actions, tokens
        results[condition.name] = {
            "cluster": condition.cluster,
            "alpha": condition.alpha,
            "neurons": condition.neurons,
            **condition_stats(
                actions, config.seed, base if condition.intervention else None, tokens, base_tokens, demo_of_step
            ),
            "actions": actions.round(6).tolist(),
        }
    report = {
        "demos": str(demos),
        "steps": len(steps),
        "logged_steps": [[s.demo, s.step] for s in steps],
        "bootstrap": bootstrap,
        "config": {
            **{k: v for k, v in vars(config).items() if k != "positions"},
            "positions": config.positions if isinstance(config.positions, str) else "explicit",
        },
        "conditions": results,
        "provenance": provenance(
            [demos], config={"alphas": list(config.alphas), "seed": config.seed}, seed=config.seed
        ),
    }
    if out_dir is not None:
        write_probe(report, out_dir)
    return report


def format_probe_table(report: Mapping[str, Any]) -> str:
    """A short text table: one row per condition."""
    header = (
        f"{'condition':<24} {'|dpos|/step':>12} {'95% CI':>21} {'vs unsteered':>13} {'95% CI':>21} "
        f"{'rel':>7} {'changed':>8} {'tok TV':>7}"
    )
    boot = report.get("bootstrap") or {}
    lines = [
        f"open-loop probe on {report['steps']} logged steps of "
        + (f"{boot['demos']} demos in " if boot.get("demos") is not None else "")
        + f"{report['demos']}"
        + (" (95% CIs: bootstrap over demos)" if boot else "")
    ]
    if boot.get("warning"):
        lines.append(f"warning: {boot['warning']}")
    lines.append(header)
    for name, row in report["conditions"].items():
        mean, (low, high) = row["delta_pos_norm"]["mean"], row["delta_pos_norm"]["ci95"]
        line = f"{name:<24} {mean:>12.5f} [{low:>8.5f}, {high:>8.5f}]"
        vs = row.get("vs_unsteered")
        if vs:
            change, (clow, chigh) = vs["delta_pos_norm_change"]["mean"], vs["delta_pos_norm_change"]["ci95"]
            rel = f"{vs['relative_change']:+.1%}" if vs["relative_change"] is not None else "-"
            tv = f"{vs['token_tv_distance']:.3f}" if vs["token_tv_distance"] is not None else "-"
            line += f" {change:>+13.5f} [{clow:>+8.5f}, {chigh:>+8.5f}] {rel:>7} {vs['changed_steps']:>8.0%} {tv:>7}"
        lines.append(line)
    return "\n".join(lines)


def write_probe(report: Mapping[str, Any], out_dir: Path | str) -> tuple[Path, Path]:
    out_dir = Path(out_dir)
    json_path = write_json_atomic(out_dir / PROBE_JSON, report)
    text_path = write_text_atomic(out_dir / PROBE_TEXT, format_probe_table(report) + "\n")
    return json_path, text_path
