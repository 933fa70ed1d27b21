"""Interventions as specs that :mod:`interp.hooks` applies, and the open-loop steering probe.

``NeuronOverride(neurons, alpha)`` is Häon et al.'s steering: the chosen FFN neurons (flat indices,
``layer * d_ffn + neuron``) are set to ``alpha`` at the input of ``down_proj``, at every position
and every forward pass by default (their OpenVLA hook, which under KV-cache decoding also hits each
action-token step); ``phase="prefill"`` is their pi0-FAST variant. ``VectorAdd`` adds a vector to
an activation (the residual stream by default). A spec's ``apply(adapter)`` is a context manager;
:func:`apply_interventions` composes several.

The probe (:func:`probe_steer`) replays logged observations from a LIBERO-format file and compares
the actions a policy predicts unsteered, steered by a cluster at each alpha, and steered by a
random cluster with as many neurons per layer (seeded): mean |delta pos| per step (the norm of the
action's translation part a[:3]), per-axis means, their paired differences from unsteered, and
the action-bin histogram, with 95 % intervals from a cluster bootstrap over demos: the steps of one
demo are not independent, so whole demos are resampled (fewer than two demos give no interval,
fewer than ``FEW_DEMOS`` a warning in probe.json and the table).
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ContextManager, Protocol

import numpy as np
import torch

from interp.adapters.base import ActionNormStats, VLAAdapter
from interp.hooks import Phase, Positions, Site, add_vector, compose, override_neurons
from interp.token_space import NeuronCluster, check_cluster_model, random_like
from rollouts.metrics import cluster_bootstrap_mean_ci
from vla_steer.errors import VlaSteerError
from vla_steer.files import atomic_path, provenance, write_json_atomic

AXES: tuple[str, ...] = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
PROBE_JSON, PROBE_TEXT = "probe.json", "probe.txt"
FEW_DEMOS = 10          # below this many demos, a percentile bootstrap over demos is a rough interval


class Intervention(Protocol):
    def apply(self, adapter: VLAAdapter) -> ContextManager[Any]: ...


@dataclass(frozen=True)
class NeuronOverride:
    """Set FFN neurons (flat indices) to ``alpha`` at ``positions`` in passes of ``phase``."""

    neurons: tuple[int, ...]
    alpha: float
    positions: Positions = "all"
    phase: Phase = "every_step"
    group: str | None = None

    @classmethod
    def from_cluster(cls, cluster: NeuronCluster, alpha: float, positions: Positions = "all",
                     phase: Phase = "every_step", group: str | None = None) -> NeuronOverride:
        return cls(tuple(cluster.flat_indices), float(alpha), positions, phase, group)

    def by_layer(self, d_ffn: int) -> dict[int, list[int]]:
        out: dict[int, list[int]] = {}
        for flat in self.neurons:
            layer, neuron = divmod(int(flat), d_ffn)
            out.setdefault(layer, []).append(neuron)
        return out

    def apply(self, adapter: VLAAdapter) -> ContextManager[None]:
        spec = adapter.group(self.group)
        bad = [f for f in self.neurons if not 0 <= f < spec.n_layers * spec.d_ffn]
        if bad:
            raise VlaSteerError(f"neuron flat index {bad[0]} out of range: the model has {spec.n_layers} layers x "
                                f"{spec.d_ffn} neurons")
        return override_neurons(adapter, self.by_layer(spec.d_ffn), self.alpha, self.positions, self.phase, self.group)


@dataclass(frozen=True)
class VectorAdd:
    """Add ``scale * vector`` to the activation at ``site`` of ``layer`` (default the residual stream)."""

    layer: int
    vector: torch.Tensor | Sequence[float]
    scale: float = 1.0
    site: str = "resid"
    positions: Positions = "all"
    phase: Phase = "every_step"
    group: str | None = None

    def apply(self, adapter: VLAAdapter) -> ContextManager[None]:
        return add_vector(adapter, Site(self.site, self.layer, self.group), self.vector, self.scale,
                          self.positions, self.phase)


@dataclass(frozen=True)
class SAEFeature:
    """Set SAE feature ``feature`` to ``value`` in the residual stream after block ``layer``.

    The residual x is moved by decode(z') - decode(z), z = encode(x), z' = z with z'_k = value:
    exactly the change in the SAE's own reconstruction, including its per-token rescale (for
    ``constant_norm_rescale``, ``(value - z_k) * W_dec[k] * |x| / sqrt(d_in)``), while x's
    reconstruction error is kept (so value = z_k is a no-op)."""

    layer: int
    sae: Any                      # sae.io.LoadedSAE
    feature: int
    value: float
    positions: Positions = "all"
    phase: Phase = "every_step"
    group: str | None = None

    def apply(self, adapter: VLAAdapter) -> ContextManager[None]:
        from interp.hooks import replace_activation

        if not 0 <= self.feature < self.sae.d_sae:
            raise VlaSteerError(f"SAE feature {self.feature} out of range: the SAE has {self.sae.d_sae} features")
        sae_device = self.sae.sae.W_dec.device

        def set_feature(selected: torch.Tensor, info: Any) -> torch.Tensor:
            with torch.no_grad():
                step = self.sae.feature_change(selected.to(sae_device, torch.float32), self.feature, self.value)
            return selected + step.to(selected.device, selected.dtype)

        return replace_activation(adapter, Site("resid", self.layer, self.group), set_feature, self.positions,
                                  self.phase)


_POINT_NEEDS = {"neurons": ("clusters", "alpha"), "random_neurons": ("clusters", "alpha"),
                "vector": ("vectors", "alpha"), "random_vector": ("vectors", "alpha"),
                "sae_feature": ("sae", "feature", "alpha", "layer")}


def condition_intervention(adapter: VLAAdapter, point: Any, resolve: Callable[[str], str]) -> ContextManager[Any]:
    """The intervention an experiment grid point names (types: neurons, random_neurons, vector,
    random_vector, sae_feature); relative paths go through ``resolve``."""
    from interp.token_space import load_cluster

    kind = point.type
    positions, phase = point.param("positions", "all"), point.param("phase", "every_step")
    missing = [key for key in _POINT_NEEDS.get(kind, ()) if point.param(key) is None]
    if missing:                           # rollouts.spec.validate_spec reports these before any episode
        raise VlaSteerError(f"condition {point.condition!r} ({kind}) lacks {', '.join(map(repr, missing))}")
    if kind in ("neurons", "random_neurons"):
        cluster = load_cluster(resolve(point.param("clusters")), adapter)
        size = point.param("size")
        if size is not None:              # the N members most similar to the concept
            ranked = sorted(cluster.neurons, key=lambda n: -(n.cosine if n.cosine is not None else 0.0))
            cluster = type(cluster)(cluster.concept, cluster.method, ranked[:int(size)], cluster.model,
                                    cluster.parameters, cluster.seed, cluster.provenance)
        if kind == "random_neurons":
            cluster = random_like(cluster, int(point.param("seed", 0)))
        return NeuronOverride.from_cluster(cluster, float(point.param("alpha")), positions, phase).apply(adapter)
    if kind in ("vector", "random_vector"):
        layer, direction = point_direction(point, resolve)
        if kind == "random_vector":
            from steering.directions import random_direction

            direction = random_direction(direction, int(point.param("seed", 0)))
        return VectorAdd(layer, torch.as_tensor(direction, dtype=torch.float32), float(point.param("alpha")), "resid",
                         positions, phase).apply(adapter)
    if kind == "sae_feature":
        from sae.io import load_sae

        sae = load_sae(resolve(point.param("sae")))
        return SAEFeature(int(point.param("layer")), sae, int(point.param("feature")), float(point.param("alpha")),
                          positions, phase).apply(adapter)
    raise VlaSteerError(f"condition type {kind!r} has no intervention")


def point_direction(point: Any, resolve: Callable[[str], str]) -> tuple[int, np.ndarray]:
    """(layer, residual-space direction) of a vector grid point: its vectors file's ``method``
    (default residual) at its ``layer`` (default the file's)."""
    from steering.vectors import load_vectors

    vectors = load_vectors(resolve(point.param("vectors")))
    method = point.param("method", "residual")
    if method not in vectors.methods or vectors.methods[method].space != "residual":
        usable = [m for m, v in vectors.methods.items() if v.space == "residual"]
        raise VlaSteerError(f"vectors method {method!r} is not a residual-space direction in "
                            f"{point.param('vectors')}; choose one of {usable}")
    return int(point.param("layer", vectors.layer)), vectors.methods[method].direction


def load_steer_intervention(path: Path | str, adapter: VLAAdapter, model_path: str | None = None
                            ) -> tuple[Callable[[], ContextManager[Any]], dict[str, Any]]:
    """A steering spec file (:func:`rollouts.spec.load_steer_spec`) checked against ``adapter``:
    (a factory of its intervention context, the identity a run records: the spec's file, its
    condition and the digests of the files it names). SpecError naming the file and key."""
    from rollouts.experiment import SpecError, expand_condition
    from rollouts.spec import STEER_FILE_KEYS, check_steer_spec_model, load_steer_spec
    from vla_steer.files import tree_sha256

    condition = load_steer_spec(path)
    if isinstance(condition.get("alpha"), list):
        raise SpecError(f"{path} key 'alpha' is {condition['alpha']!r}; expected one number (a list of alphas is a "
                        "sweep: give the file to an experiment condition {type: spec, file: ...})")
    check_steer_spec_model(condition, adapter, model_path)
    meta = condition.pop("_steer_spec")
    (point,) = expand_condition(condition)
    files = {condition[k]: tree_sha256(Path(condition[k])) for k in STEER_FILE_KEYS if k in condition}
    identity = {"steer_spec": meta["file"], "condition": condition, "files": files}
    return (lambda: condition_intervention(adapter, point, str)), identity


def apply_interventions(adapter: VLAAdapter, specs: Sequence[Intervention]) -> ContextManager[Any]:
    """All ``specs`` at once (entered in order, removed together)."""
    return compose(*(spec.apply(adapter) for spec in specs))


# ---- observations from logged demos ---------------------------------------------------------
@dataclass(frozen=True)
class LoggedStep:
    demo: str
    step: int
    instruction: str
    observation: dict[str, np.ndarray]


def demo_steps(path: Path | str, stride: int = 1, max_demos: int | None = None,
               max_steps: int | None = None) -> list[LoggedStep]:
    """Env-style observations (upright images, robot state) of every ``stride``-th step of the demos."""
    from rollouts.datasets import env_observation, open_demos

    if stride < 1:
        raise VlaSteerError(f"stride must be at least 1; got {stride}")
    out: list[LoggedStep] = []
    with open_demos(path) as demos:
        for index, demo in enumerate(demos):
            if max_demos is not None and index >= max_demos:
                break
            frames = slice(0, max_steps, stride)
            agent = demo.images("agentview_rgb", upright=True, frames=frames)
            wrist = demo.images("eye_in_hand_rgb", upright=True, frames=frames)
            states = demo.robot_states[frames]
            steps = range(len(demo))[frames]
            out += [LoggedStep(demo.name, t, demo.instruction, env_observation(agent[i], wrist[i], states[i]))
                    for i, t in enumerate(steps)]
    return out


def predict_actions(adapter: VLAAdapter, steps: Sequence[LoggedStep], intervention: Intervention | None = None,
                    progress: Callable[[], object] | None = None) -> np.ndarray:
    """``[N, 7]``: ``adapter.act`` on each logged step, under ``intervention`` if given."""
    actions = []
    with intervention.apply(adapter) if intervention is not None else nullcontext(), torch.no_grad():
        for step in steps:
            actions.append(np.asarray(adapter.act(step.observation, step.instruction), dtype=np.float64))
            if progress is not None:
                progress()
    return np.stack(actions)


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
        warning = (f"only {n} demos: the 95 % intervals resample {n} demos and are rough "
                   "(a percentile bootstrap over so few demos tends to be too narrow)")
    return {"unit": "demo", "demos": n, "steps": len(demos), "warning": warning}


def action_bins(adapter: VLAAdapter, actions: np.ndarray) -> np.ndarray | None:
    """Action-bin token ids ``[N, 7]`` of predicted actions, re-encoded with the adapter's codec
    (an ``action_tokens(actions)`` method where the adapter has one; else OpenVLA-style
    ``action_codec`` + ``norm_stats``); None where the adapter has neither."""
    encode = getattr(adapter, "action_tokens", None)
    if callable(encode):
        return np.asarray(encode(actions), dtype=np.int64)
    stats = getattr(adapter, "norm_stats", None)
    if adapter.action_codec is None or not isinstance(stats, ActionNormStats):
        return None
    return np.asarray(adapter.action_codec.encode(stats.normalize(actions)), dtype=np.int64)


def _histogram(tokens: np.ndarray | None) -> dict[str, dict[int, int]] | None:
    if tokens is None:
        return None
    out = {}
    for dim, axis in enumerate(AXES[: tokens.shape[1]]):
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


def condition_stats(actions: np.ndarray, seed: int, base: np.ndarray | None = None,
                    tokens: np.ndarray | None = None, base_tokens: np.ndarray | None = None,
                    demos: Sequence[str] | None = None) -> dict[str, Any]:
    """Translation norm and per-axis means with 95 % intervals from a bootstrap over ``demos`` (the
    demo each row came from; None: every row its own demo); against ``base``, paired differences."""
    demos = [str(i) for i in range(len(actions))] if demos is None else list(demos)
    norm = np.linalg.norm(actions[:, :3], axis=1)
    stats: dict[str, Any] = {
        "steps": int(len(actions)),
        "delta_pos_norm": _mean_ci(norm, seed, demos),
        "per_axis": {axis: _mean_ci(actions[:, i], seed, demos) for i, axis in enumerate(AXES[: actions.shape[1]])},
        "token_histogram": _histogram(tokens),
    }
    if base is not None:
        base_norm = np.linalg.norm(base[:, :3], axis=1)
        stats["vs_unsteered"] = {
            "delta_pos_norm_change": _mean_ci(norm - base_norm, seed, demos),
            "relative_change": float(norm.mean() / base_norm.mean() - 1.0) if base_norm.mean() > 0 else None,
            "per_axis_change": {axis: _mean_ci(actions[:, i] - base[:, i], seed, demos)
                                for i, axis in enumerate(AXES[: actions.shape[1]])},
            "changed_steps": float(np.mean(np.any(actions != base, axis=1))),
            "token_tv_distance": _total_variation(tokens, base_tokens) if tokens is not None and base_tokens is not None else None,
        }
    return stats


# ---- the probe ------------------------------------------------------------------------------
@dataclass
class ProbeConfig:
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


def _conditions(clusters: Sequence[tuple[str, NeuronCluster]], config: ProbeConfig) -> list[_Condition]:
    conditions = [_Condition("unsteered", "-", None, None)]
    for label, cluster in clusters:
        control = random_like(cluster, config.seed) if config.random_control else None
        for alpha in config.alphas:
            conditions.append(_Condition(f"{label}@{alpha:g}", label, float(alpha), NeuronOverride.from_cluster(
                cluster, alpha, config.positions, config.phase), cluster.flat_indices))
            if control is not None:
                conditions.append(_Condition(f"random({label})@{alpha:g}", f"random({label})", float(alpha),
                                             NeuronOverride.from_cluster(control, alpha, config.positions, config.phase),
                                             control.flat_indices))
    return conditions


def probe_steer(adapter: VLAAdapter, clusters: Sequence[tuple[str, NeuronCluster]], demos: Path | str,
                out_dir: Path | str | None = None, config: ProbeConfig | None = None,
                progress: Callable[[], object] | None = None) -> dict[str, Any]:
    """Open-loop action shift of each (label, cluster) at each alpha, against unsteered and a random
    cluster of the same per-layer sizes. Writes ``probe.json`` and ``probe.txt`` to ``out_dir``."""
    config = config or ProbeConfig()
    for label, cluster in clusters:
        check_cluster_model(cluster, adapter, label)
    steps = demo_steps(demos, config.stride, config.max_demos, config.max_steps)
    if not steps:
        raise VlaSteerError(f"{demos}: no logged steps to probe (check --max-demos / --max-steps)")
    results: dict[str, Any] = {}
    base = base_tokens = None
    demo_of_step = [s.demo for s in steps]
    bootstrap = bootstrap_note(demo_of_step)
    if bootstrap["warning"]:
        import warnings

        from steering.entanglement import SmallSampleWarning

        warnings.warn(f"probe on {demos}: {bootstrap['warning']}", SmallSampleWarning, stacklevel=2)
    for condition in _conditions(clusters, config):
        actions = predict_actions(adapter, steps, condition.intervention, progress)
        tokens = action_bins(adapter, actions)
        if condition.intervention is None:
            base, base_tokens = actions, tokens
        results[condition.name] = {"cluster": condition.cluster, "alpha": condition.alpha,
                                   "neurons": condition.neurons,
                                   **condition_stats(actions, config.seed, base if condition.intervention else None,
                                                     tokens, base_tokens, demo_of_step),
                                   "actions": actions.round(6).tolist()}
    report = {"demos": str(demos), "steps": len(steps), "logged_steps": [[s.demo, s.step] for s in steps],
              "bootstrap": bootstrap,
              "config": {**{k: v for k, v in vars(config).items() if k != "positions"},
                         "positions": config.positions if isinstance(config.positions, str) else "explicit"},
              "conditions": results,
              "provenance": provenance([demos], config={"alphas": list(config.alphas), "seed": config.seed},
                                       seed=config.seed)}
    if out_dir is not None:
        write_probe(report, out_dir)
    return report


def format_probe_table(report: Mapping[str, Any]) -> str:
    """A short text table: one row per condition."""
    header = (f"{'condition':<24} {'|dpos|/step':>12} {'95% CI':>21} {'vs unsteered':>13} {'95% CI':>21} "
              f"{'rel':>7} {'changed':>8} {'tok TV':>7}")
    boot = report.get("bootstrap") or {}
    lines = [f"open-loop probe on {report['steps']} logged steps of "
             + (f"{boot['demos']} demos in " if boot.get("demos") is not None else "") + f"{report['demos']}"
             + (" (95% CIs: bootstrap over demos)" if boot else "")]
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
    text_path = out_dir / PROBE_TEXT
    with atomic_path(text_path) as tmp:
        tmp.write_text(format_probe_table(report) + "\n")
    return json_path, text_path
