"""Linear probes per layer and position kind, for the labels the demos carry.

Features: the residual stream after each block, averaged over the positions of one kind of the
prefill (``instruction``, ``image``, ``state``, and ``all``), one vector per frame.

Probes: ridge regression for values; for classes a ridge (least-squares, one-vs-rest) classifier by
default, or logistic regression (``classifier="logistic"``: the same verdicts here, ~10x the fit time).

Labels (from the demo HDF5 files: ``vla_steer_style`` / ``vla_steer_task`` attributes and the
per-step arrays)
    ``speed``        the style's speed word (quickly / slowly / default)      class (logistic)
    ``height``       the style's height word (high / low / default)            class
    ``task``         the task                                                  class
    ``phase``        the third of its episode a frame falls in (begin / middle / end)   class
    ``progress``     t / (T - 1) within the episode                            value (ridge)
    ``translation``  |a_t[:3]|, the expert's commanded displacement that step  value

Held-out scores come from k-fold cross-validation split by episode (frames of one episode are
never on both sides), with 95 % intervals from a bootstrap over episodes. The control task
(Hewitt & Liang 2019) gives every run of frames over which the real label is constant (a whole
episode for speed, height and task; a third of one for phase; one frame for values) a label drawn
by permuting those runs' labels: the same classes, frequencies and run structure, but unrelated
to the input. Selectivity = score - control score, on the same held-out frames (R^2 floored at 0,
the score of predicting the mean); a probe whose
selectivity interval does not exclude 0 is flagged ``selective: false``: what it reaches, it
reaches by fitting frames, not by reading the label out.

The best probe of each label (largest selectivity) is refit on every frame and handed to a
direction sink (the CLI's saves a steering vectors file, residual space), one method per class
(``probe:<class>``; ``probe`` for a value): the weight's unit direction scaled by the distance
between the class mean and the rest's along it, so ``VectorAdd`` with scale 1 moves a frame by
about one class separation.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from interp.activations.frames import demo_frames
from interp.denoising import converted_observation, expert_groups, frame_noise, plans_chunks
from interp.hooks import capture, sites
from interp.patching import Side, row_batches
from rollouts.datasets import demo_files, open_demos
from rollouts.tasks import parse_style
from vla_steer.errors import VlaSteerError
from vla_steer.files import provenance, save_figure, write_json_atomic

FORMAT = "vla-steer-probes/1"
PROBES_JSON, PROBES_PNG = "probes.json", "probes.png"
#: label -> "class" (logistic regression) or "value" (ridge regression)
LABELS: dict[str, str] = {
    "speed": "class",
    "height": "class",
    "task": "class",
    "phase": "class",
    "progress": "value",
    "translation": "value",
}
PHASES: tuple[str, ...] = ("begin", "middle", "end")
POOLED_KINDS: tuple[str, ...] = ("instruction", "image", "state", "all")


class ProbeError(VlaSteerError):
    """A label, layer or data set that cannot be probed as asked."""


# --------------------------------------------------------------------------------------------
# Frames, labels and features
# --------------------------------------------------------------------------------------------
@dataclass
class ProbeData:
    """``features`` ``[N, layers, kinds, d]``; ``episodes`` ``[N]``; ``labels`` name -> ``[N]``."""

    features: np.ndarray
    layers: list[int]
    kinds: list[str]
    episodes: np.ndarray
    labels: dict[str, np.ndarray] = field(default_factory=dict)


def _episode_info(path: Path | str) -> list[dict[str, Any]]:
    """Per episode (in :func:`interp.activations.frames.demo_frames`' order): style, task, actions."""
    out = []
    for file in demo_files(path):
        with open_demos(file) as demos:
            out += [
                {"style": demo.style or "", "task": demo.task or demo.instruction, "actions": demo.actions}
                for demo in demos
            ]
    return out


def frame_labels(info: Mapping[str, Any], step: int) -> dict[str, Any]:
    """Every label of one frame of an episode described by ``info``."""
    style = parse_style(info["style"])
    length = len(info["actions"])
    return {
        "speed": style.speed or "default",
        "height": style.height or "default",
        "task": info["task"],
        "phase": PHASES[min(len(PHASES) - 1, len(PHASES) * step // length)],
        "progress": step / max(length - 1, 1),
        "translation": float(np.linalg.norm(info["actions"][step, :3])),
    }


def probe_frames(path: Path | str, stride: int = 5, max_demos: int | None = None) -> tuple[list, list[dict]]:
    """(frames, their labels) of every ``stride``-th step of the demos at ``path``."""
    if stride < 1:
        raise ProbeError(f"stride must be at least 1; got {stride}")
    info = _episode_info(path)
    frames, labels = [], []
    for frame in demo_frames(path, stride):
        if max_demos is not None and frame.episode >= max_demos:
            break
        frames.append(frame)
        labels.append(frame_labels(info[frame.episode], frame.step))
    return frames, labels


def pooled_features(
    adapter: Any,
    frames: Sequence[Any],
    layers: Sequence[int],
    batch_size: int = 64,
    progress: Callable[[int, int], object] | None = None,
) -> tuple[np.ndarray, list[str]]:
    """``[N, layers, kinds, d]``: each frame's residual after each block, averaged over the prompt
    positions of each kind (and ``all``), from one prefill per batch of frames."""
    import torch

    sides = [Side(frame.instruction, frame.observation) for frame in frames]
    site_list = sites("resid", layers)
    out: np.ndarray | None = None
    kinds: list[str] = []
    done = 0
    for indices, rows in row_batches(adapter, sides, batch_size):
        with torch.no_grad(), capture(adapter, site_list, positions="all", phase="prefill") as cap:
            adapter.forward(rows.inputs)
        kinds = kinds or [k for k in POOLED_KINDS if k == "all" or k in rows.kinds]
        stacked = torch.stack([cap.for_site(site)[0].value.float() for site in site_list], dim=1)  # [n, L, T, d]
        pooled = torch.stack([_pool(stacked, rows.kinds, kind) for kind in kinds], dim=2)  # [n, L, K, d]
        if out is None:
            out = np.zeros((len(frames), len(site_list), len(kinds), pooled.shape[-1]), dtype=np.float32)
        out[indices] = pooled.numpy()
        done += len(indices)
        if progress is not None:
            progress(done, len(frames))
    return out, kinds


#: Pools of the action expert's features: every denoising step, the first, the last (all chunk positions).
DENOISING_POOLS: tuple[str, ...] = ("all_steps", "first_step", "last_step")


def denoising_features(
    adapter: Any,
    frames: Sequence[Any],
    layers: Sequence[int],
    seed: int = 0,
    batch_size: int = 64,
    progress: Callable[[int, int], object] | None = None,
) -> np.ndarray:
    """``[N, layers, pools, d]``: each frame's action-expert residual after each block, averaged over
    the chunk's positions and the denoising steps of each pool (:data:`DENOISING_POOLS`), the chunk
    sampled from the noise the frame's episode draws in a rollout (seed + episode)."""
    import torch

    _, action = expert_groups(adapter)
    site_list = sites("resid", layers, action)
    out = np.zeros((len(frames), len(site_list), len(DENOISING_POOLS), adapter.group(action).d_model), np.float32)
    for start in range(0, len(frames), batch_size):
        batch = frames[start : start + batch_size]
        noise = torch.cat([frame_noise(adapter, seed + f.episode, f.step) for f in batch])
        observations = [converted_observation(adapter, f.observation) for f in batch]
        with torch.no_grad(), capture(adapter, site_list, positions="all", phase="every_step") as cap:
            adapter.chunk_rows(observations, [f.instruction for f in batch], noise)
        for l, site in enumerate(site_list):
            steps = torch.stack([r.value.float().mean(1) for r in cap.for_site(site)], dim=1)  # [n, S, d]
            pools = torch.stack([steps.mean(1), steps[:, 0], steps[:, -1]], dim=1)
            out[start : start + len(batch), l] = pools.numpy()
        if progress is not None:
            progress(min(start + batch_size, len(frames)), len(frames))
    return out


def _pool(stacked: Any, kinds: Sequence[str], kind: str) -> Any:
    chosen = [i for i, k in enumerate(kinds) if kind == "all" or k == kind]
    return stacked[:, :, chosen].mean(dim=2)


# --------------------------------------------------------------------------------------------
# Splits, controls and fits
# --------------------------------------------------------------------------------------------
def episode_folds(episodes: np.ndarray, folds: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(train, test) frame indices per fold; every episode's frames are on one side only."""
    unique = np.unique(episodes)
    if len(unique) < 2:
        raise ProbeError(f"probes need frames of at least 2 episodes to hold some out; got {len(unique)}")
    order = np.random.default_rng(seed).permutation(unique)
    parts = np.array_split(order, min(folds, len(unique)))
    return [(np.flatnonzero(~np.isin(episodes, part)), np.flatnonzero(np.isin(episodes, part))) for part in parts]


def control_labels(labels: np.ndarray, episodes: np.ndarray, seed: int = 0) -> np.ndarray:
    """Hewitt & Liang's control task: each run of consecutive frames of one episode that share a
    label gets the label of a randomly permuted run (same classes, frequencies and structure)."""
    starts = np.flatnonzero(np.r_[True, (labels[1:] != labels[:-1]) | (episodes[1:] != episodes[:-1])])
    run_of = np.cumsum(np.isin(np.arange(len(labels)), starts)) - 1
    shuffled = np.random.default_rng(seed).permutation(labels[starts])
    return shuffled[run_of]


CLASSIFIERS: tuple[str, ...] = ("ridge", "logistic")


def _model(kind: str, strength: float, classifier: str = "ridge") -> Any:
    """Standardised features, then ridge regression (values), or a ridge (least-squares) or
    logistic classifier (classes); ``strength``: ridge's alpha, logistic's 1/C."""
    from sklearn.linear_model import LogisticRegression, Ridge, RidgeClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    if kind != "class":
        head = Ridge(alpha=strength)
    elif classifier == "logistic":
        head = LogisticRegression(C=1.0 / strength, tol=1e-3, max_iter=500)
    else:
        head = RidgeClassifier(alpha=strength)
    return make_pipeline(StandardScaler(), head)


def held_out(
    x: np.ndarray,
    y: np.ndarray,
    kind: str,
    folds: list[tuple[np.ndarray, np.ndarray]],
    strength: float,
    classifier: str = "ridge",
) -> tuple[np.ndarray, float]:
    """Every frame's held-out prediction (from the fold that left its episode out) and the mean
    training score (accuracy / R^2) over the folds."""
    predictions = np.empty(len(y), dtype=y.dtype)
    train_scores = []
    for train, test in folds:
        if kind == "class" and len(np.unique(y[train])) < 2:  # one class to learn: predict it
            predictions[test], score = y[train][0], 1.0
        else:
            model = _model(kind, strength, classifier).fit(x[train], y[train])
            predictions[test], score = model.predict(x[test]), model.score(x[train], y[train])
        train_scores.append(score)
    return predictions, float(np.mean(train_scores))


def score(y: np.ndarray, predictions: np.ndarray, kind: str, rows: np.ndarray | None = None) -> float:
    """Accuracy (class) or R^2 (value) over ``rows`` (default all)."""
    rows = np.arange(len(y)) if rows is None else rows
    if kind == "class":
        return float(np.mean(y[rows] == predictions[rows]))
    spread = float(((y[rows] - y[rows].mean()) ** 2).sum())
    return 1.0 - float(((y[rows] - predictions[rows]) ** 2).sum()) / spread if spread > 0 else float("nan")


def episode_bootstrap(
    statistic: Callable[[np.ndarray], float], episodes: np.ndarray, seed: int = 0, resamples: int = 1000
) -> list[float] | None:
    """95 % percentile interval of ``statistic(frame indices)`` over resampled episodes."""
    unique = np.unique(episodes)
    if len(unique) < 2:
        return None
    members = [np.flatnonzero(episodes == e) for e in unique]
    rng = np.random.default_rng(seed)
    values = [
        statistic(np.concatenate([members[i] for i in rng.integers(0, len(unique), len(unique))]))
        for _ in range(resamples)
    ]
    values = np.asarray(values)[np.isfinite(values)]
    return [float(np.quantile(values, 0.025)), float(np.quantile(values, 0.975))] if len(values) else None


@dataclass
class ProbeConfig:
    labels: Sequence[str] = tuple(LABELS)
    layers: Sequence[int] | None = None
    folds: int = 5
    strength: float = 1.0  # alpha of the ridge probes, 1/C of the logistic one
    classifier: str = "ridge"  # for class labels: "ridge" (least squares, fast) or "logistic"
    resamples: int = 1000
    seed: int = 0


def probe_cell(x: np.ndarray, y: np.ndarray, episodes: np.ndarray, kind: str, config: ProbeConfig) -> dict[str, Any]:
    """One probe (one label, layer and position kind): held-out score, control score, selectivity."""
    folds = episode_folds(episodes, config.folds, config.seed)
    control = control_labels(y, episodes, config.seed + 1)
    real, real_train = held_out(x, y, kind, folds, config.strength, config.classifier)
    fake, fake_train = held_out(x, control, kind, folds, config.strength, config.classifier)

    def interval(fn: Callable[[np.ndarray], float]) -> list[float] | None:
        return episode_bootstrap(fn, episodes, config.seed, config.resamples)

    def selectivity(rows: np.ndarray) -> float:  # an R^2 below 0 is no better than the mean: floored there
        floor = -np.inf if kind == "class" else 0.0
        return max(score(y, real, kind, rows), floor) - max(score(control, fake, kind, rows), floor)

    ci = interval(selectivity)
    return {
        "score": score(y, real, kind),
        "ci95": interval(lambda rows: score(y, real, kind, rows)),
        "train_score": real_train,
        "control": score(control, fake, kind),
        "control_ci95": interval(lambda rows: score(control, fake, kind, rows)),
        "control_train": fake_train,
        "selectivity": selectivity(np.arange(len(y))),
        "selectivity_ci95": ci,
        "selective": bool(ci is not None and ci[0] > 0),
    }


def chance(y: np.ndarray, kind: str) -> float:
    """The majority class's share (class) or 0 (the R^2 of predicting the mean)."""
    if kind != "class":
        return 0.0
    return float(np.unique(y, return_counts=True)[1].max() / len(y))


def run_probes(
    data: ProbeData, config: ProbeConfig, progress: Callable[[int, int], object] | None = None
) -> dict[str, Any]:
    """Every label x layer x position kind; labels with a single value are reported, not fit."""
    out: dict[str, Any] = {}
    todo = [(name, l, k) for name in config.labels for l in range(len(data.layers)) for k in range(len(data.kinds))]
    done = 0
    for name in config.labels:
        y, kind = data.labels[name], LABELS[name]
        entry: dict[str, Any] = {"kind": kind, "chance": chance(y, kind), "cells": []}
        if kind == "class":
            entry["classes"] = sorted(str(c) for c in np.unique(y))
        if len(np.unique(y)) < 2:
            entry["skipped"] = f"every frame has the same {name} ({y[0]!r}): nothing to separate"
            done += len(data.layers) * len(data.kinds)
            out[name] = entry
            continue
        for l, layer in enumerate(data.layers):
            for k, positions in enumerate(data.kinds):
                cell = probe_cell(data.features[:, l, k], y, data.episodes, kind, config)
                entry["cells"].append({"layer": layer, "positions": positions, **cell})
                done += 1
                if progress is not None:
                    progress(done, len(todo))
        entry["best"] = max(entry["cells"], key=lambda c: c["selectivity"])
        out[name] = entry
    return out


# --------------------------------------------------------------------------------------------
# Directions
# --------------------------------------------------------------------------------------------
def probe_directions(
    x: np.ndarray, y: np.ndarray, kind: str, strength: float, classifier: str = "ridge"
) -> dict[str, np.ndarray]:
    """Residual-space directions of a probe refit on every frame: per class (``probe:<class>``),
    or one (``probe``) for a value; unit weight direction x the separation along it."""
    model = _model(kind, strength, classifier).fit(x, y)
    scaler, head = model[0], model[-1]
    coef = np.atleast_2d(head.coef_) / scaler.scale_
    if kind != "class":
        high = y >= np.quantile(y, 0.75)
        low = y <= np.quantile(y, 0.25)
        return {"probe": _scaled(coef[0], x[high].mean(0) - x[low].mean(0))}
    classes = [str(c) for c in head.classes_]
    rows = np.vstack([-coef[0] / 2, coef[0] / 2]) if len(classes) == 2 else coef - coef.mean(0)
    return {f"probe:{c}": _scaled(row, x[y == c].mean(0) - x[y != c].mean(0)) for c, row in zip(classes, rows)}


def _scaled(weight: np.ndarray, separation: np.ndarray) -> np.ndarray:
    unit = weight / max(float(np.linalg.norm(weight)), 1e-12)
    return unit * float(unit @ separation)


#: Where a best probe's directions go: (label, layer, {method: residual direction}, metadata) -> the
#: file written (``steering.vectors.probe_direction_writer`` saves a steering vectors file).
DirectionSink = Callable[[str, int, Mapping[str, np.ndarray], Mapping[str, Any]], Path]


def best_direction(
    data: ProbeData, name: str, entry: Mapping[str, Any], config: ProbeConfig, model: str
) -> tuple[int, dict[str, np.ndarray], dict[str, Any]]:
    """(layer, {method: residual direction}, metadata) of the best probe of ``name``, refit on every frame."""
    best = entry["best"]
    l, k = data.layers.index(best["layer"]), data.kinds.index(best["positions"])
    directions = probe_directions(
        data.features[:, l, k].astype(np.float64), data.labels[name], entry["kind"], config.strength, config.classifier
    )
    meta = {
        "source": "probe",
        "positions": best["positions"],
        "label": name,
        "score": best["score"],
        "selectivity": best["selectivity"],
        "model": model,
    }
    return int(best["layer"]), directions, meta


# --------------------------------------------------------------------------------------------
# The whole run, files and figure
# --------------------------------------------------------------------------------------------
def probe_demos(
    adapter: Any,
    demos: Path | str,
    out: Path | str,
    config: ProbeConfig,
    stride: int = 5,
    max_demos: int | None = None,
    model: str = "",
    batch_size: int = 64,
    progress: Callable[[str, int, int], object] | None = None,
    save_direction: DirectionSink | None = None,
) -> dict[str, Any]:
    """Features of the demos' frames, every probe, ``out/probes.json``, ``out/probes.png``, and each
    label's most selective probe handed to ``save_direction`` (its file recorded as ``direction_file``)."""
    if config.classifier not in CLASSIFIERS:
        raise ProbeError(f"probe classifier {config.classifier!r}: expected one of {', '.join(CLASSIFIERS)}")
    unknown = [name for name in config.labels if name not in LABELS]
    if unknown or not config.labels:
        raise ProbeError(f"probe labels {list(config.labels)}: expected some of {', '.join(LABELS)}")
    layers = list(range(adapter.n_layers)) if config.layers is None else [int(x) for x in config.layers]
    if not layers or any(not 0 <= x < adapter.n_layers for x in layers):
        raise ProbeError(f"probe layers {layers}: the model has layers 0..{adapter.n_layers - 1}")
    frames, labels = probe_frames(demos, stride, max_demos)
    if not frames:
        raise ProbeError(f"{demos}: no frames to probe (stride {stride}, max_demos {max_demos})")
    tick = (lambda stage: lambda done, total: progress(stage, done, total)) if progress else (lambda stage: None)
    features, kinds = pooled_features(adapter, frames, layers, batch_size, tick("features"))
    data = ProbeData(
        features,
        layers,
        kinds,
        np.array([f.episode for f in frames]),
        {name: np.array([row[name] for row in labels]) for name in LABELS},
    )
    results = run_probes(data, config, tick("probes"))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _save_directions(data, results, config, model, save_direction)
    experts = {}
    if plans_chunks(adapter):  # the action expert too, read during denoising
        _, action = expert_groups(adapter)
        n_action = adapter.group(action).n_layers
        action_layers = [x for x in layers if x < n_action]
        features = denoising_features(adapter, frames, action_layers, config.seed, batch_size, tick("denoising"))
        expert_data = ProbeData(features, action_layers, list(DENOISING_POOLS), data.episodes, data.labels)
        expert_results = run_probes(expert_data, config, tick(f"{action} probes"))
        _save_directions(expert_data, expert_results, config, model, save_direction, action)
        experts[action] = {"layers": action_layers, "positions": list(DENOISING_POOLS), "labels": expert_results}
    report = {
        "format": FORMAT,
        "model": model,
        "demos": str(demos),
        "frames": len(frames),
        "episodes": int(len(np.unique(data.episodes))),
        "layers": layers,
        "positions": kinds,
        "labels": results,
        **({"experts": experts} if experts else {}),
        "provenance": provenance(
            config={k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in vars(config).items()},
            stride=stride,
            max_demos=max_demos,
        ),
    }
    write_json_atomic(out / PROBES_JSON, report)
    plot_probes(report, out / PROBES_PNG)
    for group, entry in experts.items():
        plot_probes({**report, **entry}, out / f"probes_{group}.png", f"{group} expert: ")
    return report


def _save_directions(
    data: ProbeData,
    results: Mapping[str, Any],
    config: ProbeConfig,
    model: str,
    save_direction: DirectionSink | None,
    expert: str | None = None,
) -> None:
    """Each label's best probe handed to ``save_direction`` (an expert's as ``<label>_<expert>``, its
    metadata naming the expert: the ``expert`` key a vector condition needs there)."""
    if save_direction is None:
        return
    for name, entry in results.items():
        if "best" in entry:
            layer, directions, meta = best_direction(data, name, entry, config, model)
            meta = {**meta, "expert": expert} if expert else meta
            entry["direction_file"] = str(
                save_direction(f"{name}_{expert}" if expert else name, layer, directions, meta)
            )


def plot_probes(report: Mapping[str, Any], path: Path | str, title: str = "") -> Path:
    """One panel per label: held-out score by layer per position kind (band: 95 % interval),
    the control task dashed, chance dotted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n, e in report["labels"].items() if e["cells"]]
    fig, axes = plt.subplots(1, max(1, len(names)), figsize=(3.2 * max(1, len(names)), 3.0), squeeze=False)
    for ax, name in zip(axes[0], names):
        entry = report["labels"][name]
        for index, positions in enumerate(report["positions"]):
            cells = [c for c in entry["cells"] if c["positions"] == positions]
            layers = [c["layer"] for c in cells]
            color = f"C{index}"
            ax.plot(layers, [c["score"] for c in cells], marker="o", color=color, label=positions)
            bands = [c["ci95"] or [c["score"]] * 2 for c in cells]
            ax.fill_between(layers, [b[0] for b in bands], [b[1] for b in bands], color=color, alpha=0.15)
            ax.plot(layers, [c["control"] for c in cells], linestyle="--", color=color, alpha=0.7)
        ax.axhline(entry["chance"], color="grey", linestyle=":", linewidth=1)
        ax.set_title(f"{name} ({'accuracy' if entry['kind'] == 'class' else 'R^2'})", fontsize=9)
        ax.set_xlabel("layer", fontsize=8)
        ax.set_xticks(report["layers"])
    axes[0][0].legend(fontsize=7, title="solid: probe, dashed: control", title_fontsize=6)
    fig.suptitle(
        f"{title}linear probes, held out by episode ({report['frames']} frames, {report['episodes']} episodes)",
        fontsize=9,
    )
    fig.tight_layout()
    return save_figure(fig, path)


def format_probes(report: Mapping[str, Any]) -> str:
    """One line per label: its best probe (score, control, selectivity with intervals), per expert."""
    lines = [f"{report['frames']} frames of {report['episodes']} episodes"]
    lines += _label_lines(report["labels"])
    for group, entry in report.get("experts", {}).items():
        lines.append(f"{group} expert (denoising):")
        lines += _label_lines(entry["labels"])
    return "\n".join(lines)


def _label_lines(labels: Mapping[str, Any]) -> list[str]:
    lines = []
    for name, entry in labels.items():
        if "best" not in entry:
            lines.append(f"  {name:<11} skipped: {entry.get('skipped')}")
            continue
        b = entry["best"]
        ci = b["selectivity_ci95"]
        span = "" if ci is None else f" [{ci[0]:+.2f}, {ci[1]:+.2f}]"
        lines.append(
            f"  {name:<11} best L{b['layer']} {b['positions']:<11} score {b['score']:.2f} (chance "
            f"{entry['chance']:.2f}), control {b['control']:.2f}, selectivity {b['selectivity']:+.2f}{span}"
            f"{'' if b['selective'] else '  NOT SELECTIVE'}"
        )
    return lines
