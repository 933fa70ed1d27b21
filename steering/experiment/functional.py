"""Functional entanglement: steer concept A, and how far every concept B's own read-out moves, beside
the geometric entanglement |cos(A, B)| of the same directions. The seed paper reads |cos| as
entanglement but says it does not prove functional interference; this measures the interference.

A run (``vla-steer experiment run``) holds ``unsteered`` and one ``vector`` condition per concept,
named by the concept (:data:`READOUTS`), at one or more alphas; episodes are paired with their
unsteered twin by task, style and seed. Each concept is read on the tasks where its read-out can move
(the drawer on the drawer tasks, the knob on the stove tasks, the bowl on the bowl tasks, speed on
all): ``effect[A][B]`` at an alpha is the mean paired change of B's read-out when A is steered,
over B's tasks' pairs, with a 95 % percentile bootstrap that resamples pairs within each task.

``normalised[A][B] = effect[A][B] / effect[B][B]`` at the same alpha: how much of B's own steering
effect steering A produces (1 on the diagonal), with a bootstrap ratio interval (numerator and
denominator resampled together: they share the unsteered twins). It is only read where B's own
effect is significant; elsewhere it is reported as undefined.

The family of tests, declared here before any run: every (A, B, alpha) cell's paired test of B's
read-out (paired t, or Wilcoxon where t is undefined), corrected together by Holm
(:data:`FAMILY_CORRECTION`). Random directions at a concept's norm (conditions named
``<concept>_random``) are reported beside as the disruption floor, outside the family.

Geometric: |cos| between the conditions' residual directions, with a bootstrap over the demos that
made them (:func:`steering.entanglement.entanglement`). Prediction: Spearman's rank correlation,
across the ordered off-diagonal pairs, between |cos(A, B)| and |normalised[A][B]|, at each alpha.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from rollouts.metrics import ALPHA, episode_value, finite, paired_comparison
from rollouts.multiple_tests import adjust_p_values, test_p_value
from rollouts.runner import read_episodes
from steering.entanglement import entanglement
from steering.experiment.frontier import pair_key
from steering.vectors import load_vectors
from vla_steer.errors import VlaSteerError
from vla_steer.files import read_json_object, save_figure, write_json_atomic, write_text_atomic


@dataclass(frozen=True)
class Readout:
    """A concept's behavioural read-out: its metric, the tasks it is read on (those whose name holds
    ``tasks``; None: every task), and how a change is shown (``scale`` times the difference in
    ``unit``; ``relative``: as a share of the unsteered mean)."""

    metric: str
    tasks: str | None
    unit: str
    scale: float
    relative: bool = False

    def reads(self, task: str) -> bool:
        return self.tasks is None or self.tasks in task


READOUTS = {
    "faster": Readout("displacement_per_step", None, "%", 100.0, relative=True),
    "higher": Readout("peak_carry_height", "bowl", "cm", 100.0),
    "open": Readout("drawer_opened", "drawer", "cm", 100.0),
    "on": Readout("knob_turned", "stove", "deg", 180.0 / math.pi),
    "front": Readout("bowl_front_of_plate", "bowl", "cm", 100.0),
}
FAMILY_CORRECTION = "holm"
FUNCTIONAL_JSON, FUNCTIONAL_MD, FUNCTIONAL_PNG = "functional.json", "functional.md", "functional.png"
RESAMPLES = 2000


def _differences(steered: Sequence[dict], control: dict, readout: Readout) -> dict[tuple, tuple[float, float]]:
    """pair key -> (steered, unsteered) read-out, over the read-out's tasks, both finite."""
    out = {}
    for episode in steered:
        key = pair_key(episode)
        if key in control and readout.reads(episode["task"]):
            pair = (episode_value(episode, readout.metric), episode_value(control[key], readout.metric))
            if finite(pair[0]) and finite(pair[1]):
                out[key] = pair
    return out


def _stratified_draws(keys: Sequence[tuple], rng: np.random.Generator, resamples: int) -> list[np.ndarray]:
    """Index resamples of ``keys``, drawn with replacement within each task (the key's first part)."""
    by_task: dict[str, list[int]] = {}
    for i, key in enumerate(keys):
        by_task.setdefault(key[0], []).append(i)
    groups = [np.array(v) for v in by_task.values()]
    return [np.concatenate([g[rng.integers(0, len(g), len(g))] for g in groups]) for _ in range(resamples)]


def _interval(samples: np.ndarray) -> list[float]:
    samples = samples[np.isfinite(samples)]
    if len(samples) < 2:
        return [math.nan, math.nan]
    return [float(np.quantile(samples, 0.025)), float(np.quantile(samples, 0.975))]


def _cell(pairs: dict[tuple, tuple[float, float]], readout: Readout, seed: int) -> dict[str, Any]:
    """B's read-out under one steered point: the paired change, its interval and test."""
    if len(pairs) < 2:
        return {"pairs": len(pairs), "effect": math.nan, "ci95": [math.nan, math.nan], "p": math.nan}
    keys = sorted(pairs)
    treated, control = (np.array(side) for side in zip(*(pairs[k] for k in keys)))
    comparison = paired_comparison(treated, control, seed=seed)
    differences = treated - control
    draws = _stratified_draws(keys, np.random.default_rng(seed), RESAMPLES)
    norm = readout.scale / float(control.mean()) if readout.relative else readout.scale
    boot = np.array([differences[d].mean() for d in draws])
    return {
        "pairs": len(keys),
        "difference": float(differences.mean()),
        "effect": float(differences.mean()) * norm,
        "ci95": [v * norm for v in _interval(boot)],
        "p": float(test_p_value(comparison, readout.metric)),
        "mde80": float(comparison["mde80"]) * norm,  # unadjusted, two-sided 0.05 (rollouts.metrics.paired_mde)
    }


def _normalised(cross: dict, own: dict, seed: int) -> dict[str, Any]:
    """effect of A on B over B's own effect on B, on the pairs both have, with a joint bootstrap."""
    keys = sorted(set(cross) & set(own))
    if len(keys) < 2:
        return {"value": math.nan, "ci95": [math.nan, math.nan]}
    a = np.array([cross[k][0] - cross[k][1] for k in keys])
    b = np.array([own[k][0] - own[k][1] for k in keys])
    draws = _stratified_draws(keys, np.random.default_rng(seed), RESAMPLES)
    with np.errstate(divide="ignore", invalid="ignore"):
        boot = np.array([a[d].mean() / b[d].mean() for d in draws])
    return {"value": float(a.mean() / b.mean()) if b.mean() else math.nan, "ci95": _interval(boot)}


def _points(episodes: Sequence[dict]) -> tuple[dict, dict[str, list[dict]]]:
    control, by_point = {}, {}
    for episode in sorted(episodes, key=pair_key):
        if episode.get("error") is not None:
            continue
        if episode["condition"] == "unsteered":
            control[pair_key(episode)] = episode
        else:
            by_point.setdefault(episode["condition"], []).append(episode)
    if not control:
        raise VlaSteerError("the run has no 'unsteered' episodes: functional entanglement pairs with them")
    return control, by_point


def _alpha_of(episodes: list[dict]) -> float:
    return float(episodes[0]["params"]["alpha"])


def functional_entanglement(run_dir: Path | str, out: Path | str | None = None, seed: int = 0) -> dict[str, Any]:
    """The matrices of a run (module docstring), written to ``functional.json`` / ``.md`` / ``.png``
    in ``out`` (default: the run's folder); returns the result."""
    run_dir = Path(run_dir)
    out = run_dir if out is None else Path(out)
    episodes = list(read_episodes(run_dir))
    control, by_point = _points(episodes)
    concepts = [c for c in READOUTS if any(eps[0]["condition_name"] == c for eps in by_point.values())]
    if len(concepts) < 2:
        raise VlaSteerError(
            f"{run_dir}: functional entanglement needs vector conditions named by at least two of "
            f"{', '.join(READOUTS)}; the run has {', '.join(sorted(by_point)) or 'none'}"
        )
    steered = {(eps[0]["condition_name"], _alpha_of(eps)): eps for eps in by_point.values()}
    alphas = sorted({alpha for name, alpha in steered if name in concepts})
    pairs = {
        (a, alpha, b): _differences(steered[a, alpha], control, READOUTS[b])
        for a in concepts
        for alpha in alphas
        if (a, alpha) in steered
        for b in concepts
    }
    cells = {key: _cell(p, READOUTS[key[2]], seed) for key, p in pairs.items()}
    for key, p_adjusted in zip(cells, adjust_p_values([c["p"] for c in cells.values()], FAMILY_CORRECTION)):
        cells[key]["p_adjusted"] = p_adjusted
        low, high = cells[key]["ci95"]
        cells[key]["significant"] = p_adjusted < ALPHA and (low > 0 or high < 0)
    normalised = {}
    for a, alpha, b in cells:
        own = (b, alpha, b)
        if own in cells and cells[own]["significant"]:
            normalised[a, alpha, b] = _normalised(pairs[a, alpha, b], pairs[own], seed)
    nulls = {
        (name[: -len("_random")], alpha, b): _cell(_differences(eps, control, READOUTS[b]), READOUTS[b], seed)
        for (name, alpha), eps in steered.items()
        if name.endswith("_random") and name[: -len("_random")] in concepts
        for b in concepts
    }
    geometry = _geometry(run_dir, concepts, seed)
    result = {
        "run": str(run_dir),
        "model": _model_name(run_dir),
        "episodes": len(episodes),
        "concepts": concepts,
        "site": _site(next(eps for (name, _), eps in steered.items() if name in concepts)),
        "alphas": alphas,
        "readouts": {c: vars(READOUTS[c]) for c in concepts},
        "correction": {"method": FAMILY_CORRECTION, "tests": len(cells)},
        "cells": [{"steered": a, "alpha": alpha, "readout": b, **cell} for (a, alpha, b), cell in cells.items()],
        "normalised": [{"steered": a, "alpha": alpha, "readout": b, **n} for (a, alpha, b), n in normalised.items()],
        "random": [{"steered": a, "alpha": alpha, "readout": b, **cell} for (a, alpha, b), cell in nulls.items()],
        "geometry": geometry,
        "prediction": {str(alpha): _prediction(normalised, geometry, concepts, alpha) for alpha in alphas},
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / FUNCTIONAL_JSON, result)
    write_text_atomic(out / FUNCTIONAL_MD, functional_markdown(result))
    save_figure(functional_figure(result), out / FUNCTIONAL_PNG)
    return result


SITE_KEYS = ("expert", "layer", "positions", "phase", "steps")


def _site(episodes: list[dict]) -> dict[str, Any]:
    """Where the concepts were steered (a concept condition's site keys)."""
    params = episodes[0]["params"]
    return {key: params[key] for key in SITE_KEYS if key in params}


def _model_name(run_dir: Path) -> str | None:
    """The model a run recorded (its config.json), None without one."""
    config = run_dir / "config.json"
    return read_json_object(config).get("model", {}).get("name") if config.exists() else None


def load_functional(run_dir: Path | str) -> dict[str, Any]:
    """A run's ``functional.json`` (written by :func:`functional_entanglement`), refused when missing
    or when the run has gained or lost episodes since it was written."""
    run_dir = Path(run_dir)
    path = run_dir / FUNCTIONAL_JSON
    if not path.exists():
        raise VlaSteerError(f"{path}: no functional entanglement yet; run `vla-steer functional {run_dir}` first")
    result = read_json_object(path)
    now = sum(1 for _ in read_episodes(run_dir))
    if result.get("episodes") != now:
        raise VlaSteerError(
            f"{path} was written from {result.get('episodes')} episodes, the run now has {now}: "
            f"rerun `vla-steer functional {run_dir}`"
        )
    return result


def _geometry(run_dir: Path, concepts: list[str], seed: int) -> list[dict]:
    """|cos| between every two concepts' residual directions, with its bootstrap interval."""
    spec = read_json_object(run_dir / "spec.json")
    base = Path(spec.get("base_dir", "."))
    files = {c["name"]: c["vectors"] for c in spec.get("conditions", []) if c.get("type") == "vector"}
    contrasts = {c: load_vectors(base / files[c]).methods["residual"].contrast(c, "residual") for c in concepts}
    scores = []
    for i, a in enumerate(concepts):
        for b in concepts[i + 1 :]:
            score = entanglement(contrasts[a], contrasts[b], bootstrap=1000, seed=seed, null_samples=1000)
            scores.append({"pair": [a, b], "E": score["E"], "ci95": score["ci95"], "null_random": score["null_random"]})
    return scores


def _cos(geometry: list[dict], a: str, b: str) -> float:
    return next(s["E"] for s in geometry if set(s["pair"]) == {a, b})


def _prediction(normalised: dict, geometry: list[dict], concepts: list[str], alpha: float) -> dict[str, Any]:
    """Spearman's rho between |cos| and |normalised| over the off-diagonal pairs with both defined."""
    from scipy import stats

    points = [
        (_cos(geometry, a, b), abs(normalised[a, alpha, b]["value"]))
        for a in concepts
        for b in concepts
        if a != b and (a, alpha, b) in normalised and finite(normalised[a, alpha, b]["value"])
    ]
    if len(points) < 4:
        return {"pairs": len(points), "spearman": math.nan, "p": math.nan}
    rho, p = stats.spearmanr(*zip(*points))
    return {"pairs": len(points), "spearman": float(rho), "p": float(p)}


# ----- tables and figure ---------------------------------------------------------------------------
def _cells_at(result: dict, table: str, alpha: float) -> dict[tuple[str, str], dict]:
    return {(c["steered"], c["readout"]): c for c in result[table] if c["alpha"] == alpha}


def _fmt(value: float, interval: Sequence[float] | None = None, digits: int = 1) -> str:
    if not finite(value):
        return "n/a"
    text = f"{value:+.{digits}f}"
    if interval is not None and all(finite(v) for v in interval):
        text += f" [{interval[0]:+.{digits}f}, {interval[1]:+.{digits}f}]"
    return text


def functional_markdown(result: dict) -> str:
    concepts = result["concepts"]
    units = ", ".join(f"{c}: {r['metric']} in {r['unit']}" for c, r in result["readouts"].items())
    site = ", ".join(f"{key} {value}" for key, value in result.get("site", {}).items()) or "as the run's spec says"
    lines = [
        f"Site: {site}.",
        f"Correction: {result['correction']['method']} across {result['correction']['tests']} tests "
        "(every steered concept x read-out x alpha); * marks a change significant after it.",
        f"Read-outs ({units}); rows: the concept steered, columns: the read-out.",
        "",
    ]
    header = "| steered \\ read-out | " + " | ".join(concepts) + " |"
    rule = "|---" * (len(concepts) + 1) + "|"
    for alpha in result["alphas"]:
        effects, ratios = _cells_at(result, "cells", alpha), _cells_at(result, "normalised", alpha)
        lines += [f"**Change at alpha {alpha:g}** (95 % interval)", "", header, rule]
        for a in concepts:
            row = [
                _fmt(effects[a, b]["effect"], effects[a, b]["ci95"]) + (" *" if effects[a, b]["significant"] else "")
                if (a, b) in effects
                else "-"
                for b in concepts
            ]
            lines.append(f"| {a} | " + " | ".join(row) + " |")
        detectable = [
            np.nanmedian([effects[a, b].get("mde80", math.nan) for a in concepts if (a, b) in effects])
            for b in concepts
        ]
        lines.append("| smallest detectable (80 % power, median) | " + " | ".join(_fmt(v) for v in detectable) + " |")
        lines += ["", f"**Normalised by the read-out's own effect at alpha {alpha:g}**", "", header, rule]
        for a in concepts:
            row = [_fmt(ratios[a, b]["value"], ratios[a, b]["ci95"], 2) if (a, b) in ratios else "-" for b in concepts]
            lines.append(f"| {a} | " + " | ".join(row) + " |")
        prediction = result["prediction"][str(alpha)]
        lines += [
            "",
            f"|cos| against |normalised| at alpha {alpha:g}: Spearman {_fmt(prediction['spearman'], digits=2)} "
            f"(p {prediction['p']:.3g}, {prediction['pairs']} pairs)",
            "",
        ]
    random = result["random"]
    if random:
        lines += ["**Random directions at each concept's norm** (outside the family)", "", header, rule]
        for a in concepts:
            got = {c["readout"]: c for c in random if c["steered"] == a}
            if got:
                lines.append(
                    f"| {a}_random @{got[concepts[0]]['alpha']:g} | "
                    + " | ".join(_fmt(got[b]["effect"], got[b]["ci95"]) for b in concepts)
                    + " |"
                )
        lines.append("")
    lines += ["**Geometric entanglement |cos|** (95 % interval; random-direction null's 95th percentile)", ""]
    for score in result["geometry"]:
        ci = score["ci95"] or [math.nan, math.nan]
        lines.append(
            f"- {score['pair'][0]} / {score['pair'][1]}: {score['E']:.3f} [{ci[0]:.3f}, {ci[1]:.3f}] "
            f"(null {score['null_random']['p95']:.3f})"
        )
    return "\n".join(lines) + "\n"


def functional_figure(result: dict):
    import matplotlib.pyplot as plt

    concepts, alphas = result["concepts"], result["alphas"]
    n = len(concepts)
    fig, axes = plt.subplots(
        1, len(alphas) + 1, figsize=(2.9 * (len(alphas) + 1) + 0.8, 3.3), squeeze=False, constrained_layout=True
    )
    cos = np.eye(n)
    for score in result["geometry"]:
        i, j = (concepts.index(c) for c in score["pair"])
        cos[i, j] = cos[j, i] = score["E"]
    panels = [("geometric |cos|", cos)]
    for alpha in alphas:
        ratios = _cells_at(result, "normalised", alpha)
        grid = np.full((n, n), np.nan)
        for (a, b), cell in ratios.items():
            grid[concepts.index(a), concepts.index(b)] = abs(cell["value"])
        panels.append((f"functional |normalised|, alpha {alpha:g}", grid))
    for ax, (title, grid) in zip(axes[0], panels):
        image = ax.imshow(np.clip(grid, 0, 1), vmin=0, vmax=1, cmap="viridis")
        for i in range(n):
            for j in range(n):
                label = "n/a" if not finite(grid[i, j]) else f"{grid[i, j]:.2f}"
                ax.text(j, i, label, ha="center", va="center", fontsize=7, color="white" if grid[i, j] < 0.6 else "k")
        ax.set_xticks(range(n), concepts, rotation=45, fontsize=8)
        ax.set_yticks(range(n), concepts if ax is axes[0][0] else [], fontsize=8)
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("read-out", fontsize=8)
    axes[0][0].set_ylabel("steered", fontsize=8)
    fig.colorbar(image, ax=axes[0].tolist(), shrink=0.8, label="|cos|, |normalised| (clipped at 1)")
    return fig
