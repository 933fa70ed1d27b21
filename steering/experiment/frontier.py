"""The closed-loop frontier: what each steering method buys in its target measure, and what it costs
in task success, across its alphas.

One point per (condition, alpha) of an experiment run, paired by seed with ``unsteered``:
x = the target effect (displacement per step: relative change; peak carry height: change in cm),
y = success retained (the steered successes over the unsteered ones on the same seeds). Both come
with 95 % percentile-bootstrap intervals over the pairs (the pair is the unit that is resampled, so
the two conditions' seed-to-seed correlation is kept). Controls (``random_vector``,
``random_neurons``) are drawn as single markers at their alpha; one curve per method, in alpha order.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from rollouts.metrics import (
    ALPHA,
    cluster_bootstrap_ratio_ci,
    episode_value,
    finite,
    paired_comparison,
    supports_difference,
)
from rollouts.multiple_tests import CORRECTIONS, adjust_p_values
from rollouts.runner import read_episodes
from vla_steer.errors import VlaSteerError
from vla_steer.files import read_json_object, save_figure, write_json_atomic

#: metric -> (how the effect is expressed, axis label, scale applied to the paired difference)
METRICS = {
    "displacement_per_step": ("relative", "displacement per step vs unsteered (%)", 100.0),
    "peak_height": ("absolute", "peak height (episode maximum) vs unsteered (cm)", 100.0),
    "peak_carry_height": ("absolute", "peak carry height vs unsteered (cm)", 100.0),
}
CONTROL_TYPES = ("random_vector", "random_neurons", "other_vector")
FRONTIER_JSON, FRONTIER_PNG = "frontier.json", "frontier.png"


@dataclass
class FrontierPoint:
    """One condition point against unsteered on the same seeds."""

    point: str
    method: str  # the condition's name: one curve per name
    type: str
    alpha: float | None
    pairs: int
    effect: float  # in the metric's unit (% or cm)
    effect_ci95: tuple[float, float]
    significant: bool  # the adjusted p < 0.05 and the interval excludes zero
    p: float
    success_retained: float  # steered successes / unsteered successes
    success_retained_ci95: tuple[float, float]
    control: bool
    p_adjusted: float = math.nan  # Holm across the frontier's points (FRONTIER_CORRECTION)


#: The frontier's points are one family of tests on its target metric, corrected together.
FRONTIER_CORRECTION = "holm"


def pair_key(episode: dict) -> tuple:
    """What pairs a steered episode with its unsteered twin: the task, the style and the seed's episode."""
    return episode["task"], episode["style"], episode["episode"]


def frontier_points(
    episodes: Sequence[dict], metric: str = "displacement_per_step", baseline: str = "unsteered", seed: int = 0
) -> list[FrontierPoint]:
    """Every non-baseline point of a run's episodes, paired with ``baseline`` by (task, style, seed)."""
    if metric not in METRICS:
        raise VlaSteerError(f"--metric {metric!r}: expected one of {', '.join(METRICS)}")
    by_point: dict[str, list[dict]] = {}
    for e in sorted(episodes, key=pair_key):  # a fixed order: the bootstrap must not follow arrival
        if e.get("error") is None:
            by_point.setdefault(e["condition"], []).append(e)
    if baseline not in by_point:
        raise VlaSteerError(
            f"the run has no {baseline!r} episodes to compare with; its conditions: "
            f"{', '.join(sorted(by_point)) or 'none'}"
        )
    control = {pair_key(e): e for e in by_point.pop(baseline)}
    points = [_point(name, eps, control, metric, seed) for name, eps in sorted(by_point.items())]
    for point, p_adjusted in zip(points, adjust_p_values([p.p for p in points], FRONTIER_CORRECTION)):
        point.p_adjusted = p_adjusted
        point.significant = point.significant and p_adjusted < ALPHA
    return points


def _point(name: str, episodes: list[dict], control: dict, metric: str, seed: int) -> FrontierPoint:
    pairs = [(e, control[pair_key(e)]) for e in episodes if pair_key(e) in control]
    if not pairs:
        raise VlaSteerError(f"condition point {name!r} shares no seeds with unsteered: nothing to pair")
    kind, _, scale = METRICS[metric]
    measured = [(episode_value(a, metric), episode_value(b, metric)) for a, b in pairs]
    measured = [(a, b) for a, b in measured if finite(a) and finite(b)]  # e.g. no carry: NaN
    if not measured:
        raise VlaSteerError(f"condition point {name!r}: no pair with a finite {metric} (did any episode carry?)")
    comparison = paired_comparison(*zip(*measured), seed=seed)
    norm = scale / comparison["mean_control"] if kind == "relative" else scale
    treated, untreated = ([float(x["success"]) for x in side] for side in zip(*pairs))
    retained = sum(treated) / sum(untreated) if sum(untreated) else math.nan
    first = episodes[0]
    return FrontierPoint(
        point=name,
        method=first.get("condition_name", name.split("@")[0]),
        type=first["condition_type"],
        alpha=_alpha(first["params"]),
        pairs=len(measured),
        effect=comparison["mean_difference"] * norm,
        effect_ci95=tuple(v * norm for v in comparison["difference_ci95"]),
        significant=supports_difference(comparison),
        p=comparison["p_paired_t"],
        success_retained=retained,
        success_retained_ci95=cluster_bootstrap_ratio_ci(treated, untreated, range(len(pairs)), seed=seed),
        control=first["condition_type"] in CONTROL_TYPES,
    )


def _alpha(params: dict) -> float | None:
    value = params.get("alpha")
    return None if value is None else float(value)


def run_frontier(
    run_dir: Path | str, metric: str = "displacement_per_step", out: Path | str | None = None, task: str | None = None
) -> dict[str, Any]:
    """Points, table and figure of an experiment run: ``OUT/frontier.json`` and ``OUT/frontier.png``
    (OUT defaults to the run directory; with ``task``, that task's episodes only, written as
    ``frontier_<task>.json/.png``: pooled tasks can hide opposite effects). Returns the JSON's dict."""
    run_dir = Path(run_dir)
    episodes = list(read_episodes(run_dir))
    if not episodes:
        raise VlaSteerError(f"{run_dir}: no finished episodes (episodes.jsonl); run the experiment first")
    if task is not None:
        tasks = sorted({e["task"] for e in episodes})
        episodes = [e for e in episodes if e["task"] == task]
        if not episodes:
            raise VlaSteerError(f"--task {task!r}: the run has no episodes of it; its tasks: {', '.join(tasks)}")
    result = frontier_result(episodes, metric, run_dir, task)
    out = Path(out) if out else run_dir
    out.mkdir(parents=True, exist_ok=True)
    json_name, png_name = frontier_files(task)
    write_json_atomic(out / json_name, result)
    plot_frontier(result, out / png_name)
    return result


def frontier_result(episodes: Sequence[dict], metric: str, run_dir: Path | str, task: str | None = None) -> dict:
    """What frontier.json holds: the run, the metric and its unit, the task (None: pooled), the points."""
    return result_of(frontier_points(episodes, metric), metric, run_dir, task)  # checks the metric first


def result_of(points: Sequence[FrontierPoint], metric: str, run_dir: Path | str, task: str | None = None) -> dict:
    """frontier.json's dict of points already computed."""
    return {
        "run": str(run_dir),
        "metric": metric,
        "unit": METRICS[metric][1],
        "task": task,
        "points": [asdict(p) for p in points],
    }


def frontier_files(task: str | None = None) -> tuple[str, str]:
    """(json, png) file names of a frontier: pooled over tasks, or of one task."""
    if task is None:
        return FRONTIER_JSON, FRONTIER_PNG
    return f"frontier_{task}.json", f"frontier_{task}.png"


def load_frontier(source: Path | str | dict) -> dict[str, Any]:
    """A frontier result: the dict itself, a frontier.json, or a run directory holding one."""
    if isinstance(source, dict):
        return source
    path = Path(source)
    path = path / FRONTIER_JSON if path.is_dir() else path
    return read_json_object(path, missing=f"{path}: no frontier result; write one with `vla-steer frontier RUN`")


def _curves(points: list[dict]) -> dict[str, list[dict]]:
    curves: dict[str, list[dict]] = {}
    for p in points:
        curves.setdefault(p["method"], []).append(p)
    return {m: sorted(ps, key=lambda p: (p["alpha"] is None, p["alpha"] or 0.0)) for m, ps in curves.items()}


def plot_frontier(source: Path | str | dict, png: Path | str) -> Path:
    """:func:`frontier_figure` of a frontier result, written to ``png`` atomically."""
    return save_figure(frontier_figure(load_frontier(source)), png, dpi=110, bbox_inches="tight")


def frontier_figure(result: dict):
    """Target effect (x) against success retained (y), one curve per method with 95 % intervals on
    both axes, alphas written beside the points; controls as grey crosses; unsteered at (0, 1)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9.5, 5.5))
    draw_frontier(ax, result)
    fig.tight_layout()
    return fig


def draw_frontier(ax, result: dict, title: str | None = None, colors: Mapping[str, Any] | None = None) -> None:
    """:func:`frontier_figure`'s drawing, into ``ax`` (one panel of a larger figure); ``colors``:
    a method's colour by name (panels side by side then draw one method alike)."""
    ax.axvline(0, color="#bbb", lw=0.8)
    ax.axhline(1, color="#bbb", lw=0.8)
    ax.axhline(0.8, color="#d99", lw=0.8, ls="--", label="80 % of unsteered's success")
    ax.plot([0], [1], "ko", label="unsteered")
    controls = iter(CONTROL_MARKERS * len(result["points"]))
    for method, points in _curves(result["points"]).items():
        _draw_curve(ax, method, points, next(controls) if points[0]["control"] else None, (colors or {}).get(method))
    ax.set_xlabel(result["unit"])
    ax.set_ylabel("success retained (steered / unsteered, same seeds)")
    where = f" ({result['task']})" if result.get("task") else ""
    ax.set_title(title or f"closed-loop frontier: {Path(result['run']).name}{where}")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside: no point hidden


def has_sweep(episodes: Sequence[dict], least: int = 3) -> bool:
    """Whether some condition of a run was run at ``least`` alphas or more: a frontier to draw."""
    alphas: dict[str, set] = {}
    for e in episodes:
        if e["params"].get("alpha") is not None:
            alphas.setdefault(e.get("condition_name", e["condition"]), set()).add(e["params"]["alpha"])
    return any(len(a) >= least for a in alphas.values())


CONTROL_MARKERS = ("x", "+", "D", "s", "^")  # controls: grey, one marker each


def _draw_curve(ax, method: str, points: list[dict], control_marker: str | None = None, color: Any = None) -> None:
    x, y = np.array([p["effect"] for p in points]), np.array([p["success_retained"] for p in points])
    xerr = _err(x, [p["effect_ci95"] for p in points])
    yerr = _err(y, [p["success_retained_ci95"] for p in points])
    style = (
        dict(color="#777", marker=control_marker, ls="none", mfc="none")
        if control_marker
        else dict(marker="o", ls="-", color=color)
    )
    line = ax.errorbar(x, y, xerr=xerr, yerr=yerr, capsize=2, lw=1, ms=5, label=method, **style)
    for p, xi, yi in zip(points, x, y):
        if p["alpha"] is not None:
            ax.annotate(
                f"{p['alpha']:g}",
                (xi, yi),
                textcoords="offset points",
                xytext=(4, 3),
                fontsize=6,
                color=line[0].get_color(),
            )


def _err(center: np.ndarray, intervals: list) -> np.ndarray:
    """Errorbar half-widths from intervals; an undefined interval (nan) draws none."""
    lo = np.array([i[0] if i and finite(i[0]) else c for i, c in zip(intervals, center)], dtype=float)
    hi = np.array([i[1] if i and finite(i[1]) else c for i, c in zip(intervals, center)], dtype=float)
    return np.vstack([np.clip(center - lo, 0, None), np.clip(hi - center, 0, None)])


FRONTIER_HEADER = ("method", "type", "alpha", "pairs", "effect [95 % CI]", "p", "p_adj", "success retained [95 % CI]")


def frontier_rows(source: Path | str | dict) -> list[tuple[tuple[str, ...], bool]]:
    """One row of cells per point, methods in curve order, with whether its effect is significant
    (paired test and interval agree): what the markdown table and the HTML report show."""
    result = load_frontier(source)
    unit = "%" if METRICS[result["metric"]][0] == "relative" else " cm"
    rows = []
    for method, points in _curves(result["points"]).items():
        for p in points:
            (lo, hi), (slo, shi) = p["effect_ci95"], p["success_retained_ci95"]
            rows.append(
                (
                    (
                        method,
                        p["type"],
                        _g(p["alpha"]),
                        str(p["pairs"]),
                        f"{p['effect']:+.1f}{unit} [{_f(lo)}, {_f(hi)}]",
                        _p(p["p"]),
                        _p(p.get("p_adjusted")),  # frontiers written before the correction have none
                        f"{_pct(p['success_retained'])} [{_pct(slo)}, {_pct(shi)}]",
                    ),
                    p["significant"],
                )
            )
    return rows


def frontier_markdown(source: Path | str | dict) -> str:
    """The frontier as a markdown table; significant effects (after the correction) in bold."""
    result = load_frontier(source)
    lines = [
        f"Paired t-test p; p_adj: {CORRECTIONS[FRONTIER_CORRECTION]} across the {len(result['points'])} points "
        f"of this frontier; bold: p_adj < {ALPHA:g} and the interval excludes zero.",
        "",
        "| " + " | ".join(FRONTIER_HEADER) + " |",
        "|" + "---|" * len(FRONTIER_HEADER),
    ]
    for cells, significant in frontier_rows(result):
        cells = list(cells)
        if significant:
            cells[4] = "**" + cells[4].replace(" [", "** [", 1)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _g(value: Any) -> str:
    return "" if value is None else f"{value:g}"


def _f(value: Any) -> str:
    return f"{value:+.1f}" if finite(value) else "n/a"


def _p(value: Any) -> str:
    return f"{value:.2g}" if finite(value) else "n/a"


def _pct(value: Any) -> str:
    return f"{100 * value:.0f} %" if finite(value) else "n/a"
