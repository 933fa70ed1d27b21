"""Functional entanglement: steer concept A, and how far every concept B's own read-out moves, beside
the geometric entanglement |cos(A, B)| of the same directions. The seed paper reads |cos| as
entanglement but says it does not prove functional interference; this measures the interference.

A run (``vla-steer experiment run``) holds ``unsteered`` and one direction condition (``vector`` or
``other_vector``; or ``neurons``, a token-space cluster set to alpha) per concept, named by the
concept (:data:`READOUTS`), at one or more alphas;
episodes are paired with their unsteered twin by task, style and seed. A run may hold several
methods' directions for the same concepts: a condition named ``<method>:<concept>`` (``sae_top1:open``)
belongs to that method, a plain ``<concept>`` to its direction's vectors method (``residual`` unless
the condition names another). A method's concepts are compared at the same alpha, so their conditions
should push alike (alpha times each concept's residual mean difference: an ``other_vector`` scaled to
its ``residual``). Each concept is read on the tasks where its read-out can move (the drawer on the
drawer tasks, the knob on the stove tasks, the bowl on the bowl tasks, speed on all):
``effect[M][A][B]`` at an alpha is the mean paired change of B's read-out when method M steers A,
over B's tasks' pairs, with a 95 % percentile bootstrap that resamples pairs within each task.

``normalised[M][A][B] = effect[M][A][B] / effect[M][B][B]`` at the same alpha: how much of B's own
steering effect (by the same method) steering A produces (1 on the diagonal), with a bootstrap ratio
interval (numerator and denominator resampled together: they share the unsteered twins). It is only
read where B's own effect is significant; elsewhere it is reported as undefined.

The family of tests, declared here before any run: every (method, A, B, alpha) cell's paired test of
B's read-out (paired t, or Wilcoxon where t is undefined), corrected together by Holm
(:data:`FAMILY_CORRECTION`). Random directions at a concept's norm (conditions named
``<concept>_random``) are reported beside as the disruption floor, outside the family.

Geometric: per method, |cos| between its conditions' directions, with a bootstrap over the demos that
made them (:func:`steering.entanglement.entanglement`). Prediction: Spearman's rank correlation,
across a method's ordered off-diagonal pairs, between |cos(A, B)| and |normalised[A][B]|, at each alpha.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from interp.adapters.inspect import load_adapter
from interp.token_space import load_cluster
from rollouts.metrics import ALPHA, episode_value, finite, paired_comparison
from rollouts.multiple_tests import adjust_p_values, test_p_value
from rollouts.runner import read_episodes
from steering.directions import Contrast
from steering.entanglement import entanglement
from steering.experiment.frontier import pair_key
from steering.experiment.spec import resolve_spec_path
from steering.vectors import cluster_direction, load_vectors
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


RANDOM_SUFFIX = "_random"


def method_and_name(name: str, params: dict) -> tuple[str, str]:
    """(method, concept or ``<concept>_random``) of a condition, from its name and its parameters (a
    spec's condition, or a steered episode's ``params``; module docstring)."""
    method, _, concept = name.rpartition(":")
    return method or params.get("method", "residual"), concept


def _steered_points(by_point: dict[str, list[dict]]) -> dict[tuple[str, str, float], list[dict]]:
    """(method, concept or its random null, alpha) -> the point's episodes."""
    out = {}
    for episodes in by_point.values():
        method, name = method_and_name(episodes[0]["condition_name"], episodes[0]["params"])
        out[method, name, _alpha_of(episodes)] = episodes
    return out


def _concepts_by_method(steered: dict, spec: dict) -> dict[str, list[str]]:
    """Each method's steered concepts, in :data:`READOUTS` order; methods in the order the spec
    first names them."""
    named = [method_and_name(c.get("name", ""), c)[0] for c in spec.get("conditions", [])]
    found = {method for method, name, _ in steered if name in READOUTS}
    methods = sorted(found, key=lambda m: named.index(m) if m in named else len(named))
    return {m: [c for c in READOUTS if any(k[:2] == (m, c) for k in steered)] for m in methods}


def _families(steered: dict, control: dict, concepts: list[str], by_method: dict, seed: int):
    """The paired differences and cells of every (method, A, alpha, B), Holm-corrected as one family."""
    pairs = {
        (method, a, alpha, b): _differences(steered[method, a, alpha], control, READOUTS[b])
        for method, names in by_method.items()
        for a in names
        for alpha in sorted(alpha for m, name, alpha in steered if (m, name) == (method, a))
        for b in concepts
    }
    cells = {key: _cell(p, READOUTS[key[3]], seed) for key, p in pairs.items()}
    for key, p_adjusted in zip(cells, adjust_p_values([c["p"] for c in cells.values()], FAMILY_CORRECTION)):
        cells[key]["p_adjusted"] = p_adjusted
        low, high = cells[key]["ci95"]
        cells[key]["significant"] = p_adjusted < ALPHA and (low > 0 or high < 0)
    return pairs, cells


def functional_entanglement(run_dir: Path | str, out: Path | str | None = None, seed: int = 0) -> dict[str, Any]:
    """The matrices of a run (module docstring), written to ``functional.json`` / ``.md`` / ``.png``
    in ``out`` (default: the run's folder); returns the result."""
    run_dir = Path(run_dir)
    out = run_dir if out is None else Path(out)
    episodes = list(read_episodes(run_dir))
    control, by_point = _points(episodes)
    steered = _steered_points(by_point)
    spec = read_json_object(run_dir / "spec.json")
    by_method = _concepts_by_method(steered, spec)
    concepts = [c for c in READOUTS if any(c in names for names in by_method.values())]
    if len(concepts) < 2:
        raise VlaSteerError(
            f"{run_dir}: functional entanglement needs direction conditions named by at least two of "
            f"{', '.join(READOUTS)}; the run has {', '.join(sorted(by_point)) or 'none'}"
        )
    pairs, cells = _families(steered, control, concepts, by_method, seed)
    normalised = {
        (method, a, alpha, b): _normalised(pairs[method, a, alpha, b], pairs[method, b, alpha, b], seed)
        for method, a, alpha, b in cells
        if cells.get((method, b, alpha, b), {}).get("significant")
    }
    nulls = {
        (name.removesuffix(RANDOM_SUFFIX), alpha, b): _cell(_differences(eps, control, READOUTS[b]), READOUTS[b], seed)
        for (_, name, alpha), eps in steered.items()
        if name.endswith(RANDOM_SUFFIX) and name.removesuffix(RANDOM_SUFFIX) in concepts
        for b in concepts
    }
    geometry = {method: _geometry(spec, method, names, seed) for method, names in by_method.items()}
    alphas = {method: sorted({k[2] for k in cells if k[0] == method}) for method in by_method}
    first = next(eps for (method, name, _), eps in steered.items() if name in by_method.get(method, ()))
    result = {
        "run": str(run_dir),
        "model": _model_name(run_dir),
        "episodes": len(episodes),
        "methods": list(by_method),
        "concepts": concepts,
        "concepts_by_method": by_method,
        "site": _site(first),
        "alphas": alphas,
        "readouts": {c: vars(READOUTS[c]) for c in concepts},
        "correction": {"method": FAMILY_CORRECTION, "tests": len(cells)},
        "cells": [_entry(key, cell) for key, cell in cells.items()],
        "normalised": [_entry(key, n) for key, n in normalised.items()],
        "random": [{"steered": a, "alpha": alpha, "readout": b, **cell} for (a, alpha, b), cell in nulls.items()],
        "geometry": geometry,
        "prediction": {
            method: {
                str(alpha): _prediction(normalised, geometry[method], method, names, alpha) for alpha in alphas[method]
            }
            for method, names in by_method.items()
        },
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / FUNCTIONAL_JSON, result)
    write_text_atomic(out / FUNCTIONAL_MD, functional_markdown(result))
    save_figure(functional_figure(result), out / FUNCTIONAL_PNG)
    return result


def _entry(key: tuple, values: dict) -> dict:
    method, a, alpha, b = key
    return {"method": method, "steered": a, "alpha": alpha, "readout": b, **values}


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
    if "methods" not in result:
        raise VlaSteerError(
            f"{path} was written before runs could hold several methods: rerun `vla-steer functional {run_dir}`"
        )
    now = sum(1 for _ in read_episodes(run_dir))
    if result.get("episodes") != now:
        raise VlaSteerError(
            f"{path} was written from {result.get('episodes')} episodes, the run now has {now}: "
            f"rerun `vla-steer functional {run_dir}`"
        )
    return result


def _geometry(spec: dict, method: str, concepts: list[str], seed: int) -> list[dict]:
    """|cos| between every two of a method's concepts' directions (the run's spec.json names their
    files), with its bootstrap interval."""
    base = Path(spec.get("base_dir", "."))
    model = functools.cache(lambda: load_adapter(resolve_spec_path(base, spec["model"])))  # for clusters only
    directions = {}
    for condition in spec.get("conditions", []):
        got_method, name = method_and_name(condition.get("name", ""), condition)
        if condition.get("type") in DIRECTION_TYPES and got_method == method and name in concepts:
            directions[name] = _contrast(condition, name, base, model)
    scores = []
    for i, a in enumerate(concepts):
        for b in concepts[i + 1 :]:
            score = entanglement(directions[a], directions[b], bootstrap=1000, seed=seed, null_samples=1000)
            scores.append({"pair": [a, b], "E": score["E"], "ci95": score["ci95"], "null_random": score["null_random"]})
    return scores


def _contrast(condition: dict, name: str, base: Path, model: Callable[[], Any]) -> Contrast:
    """A condition's direction: its vectors file's, or its cluster's (fixed: no sampling to resample)."""
    if condition["type"] == "neurons":
        adapter = model()
        direction = cluster_direction(adapter, load_cluster(base / condition["clusters"], adapter))
        empty = np.zeros((1, len(direction)))
        return Contrast(name, empty, empty, fixed=direction)
    vectors_method = condition.get("method", "residual")
    return load_vectors(base / condition["vectors"]).methods[vectors_method].contrast(name, vectors_method)


#: The condition types a concept is steered by, whose directions |cos| is taken between: a direction
#: added (vector, other_vector), or a token-space cluster's neurons set (neurons: the sum of their
#: value vectors, steering.vectors.cluster_direction).
DIRECTION_TYPES = ("vector", "other_vector", "neurons")


def _cos(geometry: list[dict], a: str, b: str) -> float:
    return next(s["E"] for s in geometry if set(s["pair"]) == {a, b})


def _prediction(
    normalised: dict, geometry: list[dict], method: str, concepts: list[str], alpha: float
) -> dict[str, Any]:
    """Spearman's rho between |cos| and |normalised| over a method's off-diagonal pairs with both defined."""
    from scipy import stats

    points = [
        (_cos(geometry, a, b), abs(normalised[key]["value"]))
        for a in concepts
        for b in concepts
        if a != b and (key := (method, a, alpha, b)) in normalised and finite(normalised[key]["value"])
    ]
    if len(points) < 4:
        return {"pairs": len(points), "spearman": math.nan, "p": math.nan}
    rho, p = stats.spearmanr(*zip(*points))
    return {"pairs": len(points), "spearman": float(rho), "p": float(p)}


# ----- tables and figure ---------------------------------------------------------------------------
def _cells_at(result: dict, table: str, method: str, alpha: float) -> dict[tuple[str, str], dict]:
    return {(c["steered"], c["readout"]): c for c in result[table] if c.get("method") == method and c["alpha"] == alpha}


def _fmt(value: float, interval: Sequence[float] | None = None, digits: int = 1) -> str:
    if not finite(value):
        return "n/a"
    text = f"{value:+.{digits}f}"
    if interval is not None and all(finite(v) for v in interval):
        text += f" [{interval[0]:+.{digits}f}, {interval[1]:+.{digits}f}]"
    return text


def method_summary(result: dict, method: str) -> dict[str, Any]:
    """A method at its strongest alpha: which concepts move their own read-out towards their pole
    (``own``) and which away from it (``wrong_way``), how many off-target changes survive the
    correction, the largest normalised interference, and Spearman."""
    alpha = max(result["alphas"][method])
    effects, ratios = (_cells_at(result, table, method, alpha) for table in ("cells", "normalised"))
    concepts = result["concepts_by_method"][method]
    cross = [(key, n) for key, n in ratios.items() if key[0] != key[1] and finite(n["value"])]
    largest = max(cross, key=lambda item: abs(item[1]["value"]), default=None)
    return {
        "method": method,
        "alpha": alpha,
        "own": [c for c in concepts if _kept(effects.get((c, c)), +1)],
        "wrong_way": [c for c in concepts if _kept(effects.get((c, c)), -1)],
        "concepts": concepts,
        "off_target": sum(1 for (a, b), cell in effects.items() if a != b and cell["significant"]),
        "largest": None if largest is None else {"steered": largest[0][0], "readout": largest[0][1], **largest[1]},
        "prediction": result["prediction"][method][str(alpha)],
    }


def _kept(cell: dict | None, sign: int) -> bool:
    """A cell kept after the correction whose change has the given sign (every read-out grows
    towards its concept's pole)."""
    return bool(cell and cell["significant"] and sign * cell["effect"] > 0)


def summary_row(summary: dict) -> str:
    """A markdown table row of :func:`method_summary` (header: :data:`SUMMARY_HEADER`)."""
    largest = summary["largest"]
    worst = (
        "none defined"
        if largest is None
        else (f"{largest['steered']} -> {largest['readout']} {_fmt(largest['value'], largest['ci95'], 2)}")
    )
    prediction = summary["prediction"]
    rho = f"{_fmt(prediction['spearman'], digits=2)} (p {prediction['p']:.2g}, {prediction['pairs']} pairs)"
    own = f"{len(summary['own'])} of {len(summary['concepts'])} ({', '.join(summary['own']) or 'none'})"
    if summary["wrong_way"]:
        own += f"; the wrong way: {', '.join(summary['wrong_way'])}"
    return f"| {summary['method']} | {summary['alpha']:g} | {own} | {summary['off_target']} | {worst} | {rho} |"


SUMMARY_HEADER = [
    "| method | alpha | concepts moving their own read-out towards their pole * | off-target changes * "
    "| largest off-target, normalised | Spearman of \\|cos\\| and \\|normalised\\| |",
    "|---|---|---|---|---|---|",
]


def functional_markdown(result: dict) -> str:
    units = ", ".join(f"{c}: {r['metric']} in {r['unit']}" for c, r in result["readouts"].items())
    site = ", ".join(f"{key} {value}" for key, value in result.get("site", {}).items()) or "as the run's spec says"
    lines = [
        f"Site: {site}.",
        f"Correction: {result['correction']['method']} across {result['correction']['tests']} tests "
        "(every method x steered concept x read-out x alpha); * marks a change significant after it.",
        f"Read-outs ({units}); rows: the concept steered, columns: the read-out.",
        "",
        "**Each method at its strongest alpha**",
        "",
        *SUMMARY_HEADER,
        *(summary_row(method_summary(result, method)) for method in result["methods"]),
        "",
    ]
    for method in result["methods"]:
        lines += [f"### Method: {method}", "", *_method_tables(result, method)]
    lines += _random_table(result)
    for method in result["methods"]:
        lines += [
            f"**Geometric entanglement |cos| of the {method} directions** (95 % interval; "
            "random-direction null's 95th percentile)",
            "",
        ]
        for score in result["geometry"][method]:
            ci = score["ci95"] or [math.nan, math.nan]
            lines.append(
                f"- {score['pair'][0]} / {score['pair'][1]}: {score['E']:.3f} [{ci[0]:.3f}, {ci[1]:.3f}] "
                f"(null {score['null_random']['p95']:.3f})"
            )
        lines.append("")
    return "\n".join(lines).rstrip("\n") + "\n"


def _method_tables(result: dict, method: str) -> list[str]:
    """A method's change and normalised tables at each of its alphas, with its Spearman line."""
    concepts, steered = result["concepts"], result["concepts_by_method"][method]
    header = _matrix_header(concepts)
    lines = []
    for alpha in result["alphas"][method]:
        effects, ratios = _cells_at(result, "cells", method, alpha), _cells_at(result, "normalised", method, alpha)
        lines += [f"**Change at alpha {alpha:g}** (95 % interval)", "", *header]
        for a in steered:
            row = [
                _fmt(effects[a, b]["effect"], effects[a, b]["ci95"]) + (" *" if effects[a, b]["significant"] else "")
                for b in concepts
            ]
            lines.append(f"| {a} | " + " | ".join(row) + " |")
        detectable = [_median([effects[a, b].get("mde80", math.nan) for a in steered]) for b in concepts]
        lines.append("| smallest detectable (80 % power, median) | " + " | ".join(_fmt(v) for v in detectable) + " |")
        lines += ["", f"**Normalised by the read-out's own effect at alpha {alpha:g}**", ""]
        if ratios:
            lines += header
            for a in steered:
                row = [
                    _fmt(ratios[a, b]["value"], ratios[a, b]["ci95"], 2) if (a, b) in ratios else "-" for b in concepts
                ]
                lines.append(f"| {a} | " + " | ".join(row) + " |")
        else:
            lines.append("Undefined: no concept moves its own read-out significantly at this alpha.")
        prediction = result["prediction"][method][str(alpha)]
        lines += [
            "",
            f"|cos| against |normalised| at alpha {alpha:g}: Spearman {_fmt(prediction['spearman'], digits=2)} "
            f"(p {prediction['p']:.3g}, {prediction['pairs']} pairs)",
            "",
        ]
    return lines


def _matrix_header(concepts: list[str]) -> list[str]:
    """A steered x read-out table's header and rule."""
    return ["| steered \\ read-out | " + " | ".join(concepts) + " |", "|---" * (len(concepts) + 1) + "|"]


def _median(values: list[float]) -> float:
    kept = [v for v in values if finite(v)]
    return float(np.median(kept)) if kept else math.nan


def _random_table(result: dict) -> list[str]:
    concepts, random = result["concepts"], result["random"]
    if not random:
        return []
    lines = ["**Random directions at each concept's norm** (outside the family)", "", *_matrix_header(concepts)]
    for a in concepts:
        got = {c["readout"]: c for c in random if c["steered"] == a}
        if got:
            lines.append(
                f"| {a}_random @{got[concepts[0]]['alpha']:g} | "
                + " | ".join(_fmt(got[b]["effect"], got[b]["ci95"]) for b in concepts)
                + " |"
            )
    return [*lines, ""]


def functional_figure(result: dict):
    """One row per method: its directions' |cos| beside |normalised| at each of its alphas."""
    import matplotlib.pyplot as plt

    concepts, methods = result["concepts"], result["methods"]
    n, columns = len(concepts), 1 + max(len(result["alphas"][m]) for m in methods)
    fig, axes = plt.subplots(
        len(methods), columns, figsize=(2.9 * columns + 0.8, 3.3 * len(methods)), squeeze=False, constrained_layout=True
    )
    for row, method in zip(axes, methods):
        for ax in row[1 + len(result["alphas"][method]) :]:
            ax.set_visible(False)
        for ax, (title, grid) in zip(row, _panels(result, method)):
            image = ax.imshow(np.clip(grid, 0, 1), vmin=0, vmax=1, cmap="viridis")
            for i in range(n):
                for j in range(n):
                    label = "n/a" if not finite(grid[i, j]) else f"{grid[i, j]:.2f}"
                    color = "white" if not finite(grid[i, j]) or grid[i, j] < 0.6 else "k"
                    ax.text(j, i, label, ha="center", va="center", fontsize=7, color=color)
            ax.set_xticks(range(n), concepts, rotation=45, fontsize=8)
            ax.set_yticks(range(n), concepts if ax is row[0] else [], fontsize=8)
            ax.set_title(title, fontsize=8)
            ax.set_xlabel("read-out", fontsize=8)
        row[0].set_ylabel(f"{method}: steered", fontsize=8)
    fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.8, label="|cos|, |normalised| (clipped at 1)")
    return fig


def _panels(result: dict, method: str) -> list[tuple[str, np.ndarray]]:
    """A method's grids over every concept (rows steered, columns read): |cos|, then each alpha's."""
    concepts = result["concepts"]
    n = len(concepts)
    cos = np.full((n, n), np.nan)
    for c in result["concepts_by_method"][method]:
        cos[concepts.index(c), concepts.index(c)] = 1.0
    for score in result["geometry"][method]:
        i, j = (concepts.index(c) for c in score["pair"])
        cos[i, j] = cos[j, i] = score["E"]
    panels = [(f"{method}: geometric |cos|", cos)]
    for alpha in result["alphas"][method]:
        grid = np.full((n, n), np.nan)
        for (a, b), cell in _cells_at(result, "normalised", method, alpha).items():
            grid[concepts.index(a), concepts.index(b)] = abs(cell["value"])
        panels.append((f"{method}: functional |normalised|, alpha {alpha:g}", grid))
    return panels
