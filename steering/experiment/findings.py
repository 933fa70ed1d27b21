"""The findings page: the paper's open question answered from closed-loop runs, every number read
from the runs (``vla-steer findings``).

Inputs: a comparison run (every method's direction for one concept at one site, swept over alpha,
beside same-site nulls, with a declared family of tests), optionally the prompt reference run (the
same tasks and seeds, unsteered, the style word in the instruction) and the SAE evaluations
(``vla-steer sae eval`` JSON files named ``<mode>_s<seed>.json``). Per method and alpha: the target
effect and success retained (steering.experiment.frontier), the off-target change (peak carry
height) and the path deviation from the paired unsteered episode (DTW of the end-effector paths);
then each method's frontier read at matched target effects, and the geometry (|cos| with the other
concept's direction) beside the function (the off-target change at matched effect)."""

from __future__ import annotations

import math
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from interp.activations import ActivationStore
from interp.prompt_tests import dtw_distance
from rollouts.metrics import bootstrap_mean_ci, finite, grasp_onset
from rollouts.multiple_tests import family_sentence
from rollouts.runner import read_episodes
from sae.io import load_sae
from steering.directions import abs_cos
from steering.experiment.frontier import FrontierPoint, draw_frontier, frontier_points, pair_key, result_of
from steering.experiment.functional import (
    FUNCTIONAL_PNG,
    SUMMARY_HEADER,
    functional_markdown,
    load_functional,
    method_summary,
    summary_row,
)
from steering.experiment.report import check_run_dir, load_run_summary
from steering.vectors import load_vectors
from vla_steer.errors import VlaSteerError
from vla_steer.files import atomic_path, named_digest, read_json_object, save_figure, write_text_atomic

#: The target effects (relative speed change, %) each frontier is read at.
MATCHED_EFFECTS = (20.0, 40.0, -30.0)
EVAL_NAME = re.compile(r"^(?P<mode>[a-z_]+)_s(?P<seed>\d+)\.json$")


@dataclass
class MethodPoint:
    """One condition point against unsteered on the same seeds."""

    point: str
    method: str
    type: str
    alpha: float | None
    pairs: int
    effect: float  # %
    effect_ci: tuple[float, float]
    p_adjusted: float | None  # the declared family's (None: not in it, e.g. the prompt reference)
    significant: bool
    success_retained: float
    success_ci: tuple[float, float]
    height_cm: float  # peak carry height change (cm); nan where no pair carried
    height_ci: tuple[float, float]
    dtw_mm: float  # mean DTW distance from the paired unsteered path (mm)
    dtw_ci: tuple[float, float]
    control: bool
    grasp_pp: float = math.nan  # paired change of the grasp onset (share of the episode, points); nan: none
    grasp_ci: tuple[float, float] = (math.nan, math.nan)


# ----- reading a study ------------------------------------------------------------------------------
#: A study directory's parts (benchmarks/paper_question/build.sh writes them).
COMPARISON, PROMPT, EVALS, STORES = "comparison", "prompt", "eval", "acts"


def check_study(study: Path | str) -> None:
    """Refuse (VlaSteerError naming the folder) what is not a study directory: a folder whose
    ``comparison/`` is an experiment run (``prompt/`` and ``eval/`` are optional)."""
    study = Path(study)
    if not study.is_dir():
        raise VlaSteerError(f"{study}: not a directory; expected a study directory (comparison/, prompt/, eval/)")
    if not (study / COMPARISON).is_dir():
        raise VlaSteerError(
            f"{study}: no {COMPARISON}/ run; expected a study directory of benchmarks/paper_question/build.sh"
        )
    check_run_dir(study / COMPARISON)
    if (study / PROMPT).exists():
        check_run_dir(study / PROMPT)


@dataclass
class Study:
    """One model's study, read once: the comparison run's spec, model identity, summary (adjusted
    across its declared family) and finished episodes, the prompt run's episodes as conditions of
    their own, and the frontier of both against the comparison's unsteered episodes."""

    path: Path
    spec: dict
    model: dict
    summary: dict
    episodes: list[dict]
    frontier: list[FrontierPoint]

    @property
    def name(self) -> str:
        return self.model.get("name") or self.spec.get("model") or self.path.name

    @property
    def site(self) -> dict:
        """Where the residual direction acts (its condition's layer, positions, phase, expert, steps)."""
        return next((c for c in self.spec.get("conditions", []) if c.get("type") == "vector"), {})

    @property
    def title(self) -> str:
        """The model's name, and the expert where the study steers inside one (two studies of one
        model at two sites get two headings)."""
        expert = self.site.get("expert")
        return f"{self.name}, {expert} expert" if expert else self.name


def load_study(study: Path | str) -> Study:
    study = Path(study)
    check_study(study)
    run = study / COMPARISON
    summary, episodes = load_run_summary(run)
    episodes = [e for e in episodes if e.get("error") is None]
    if (study / PROMPT).is_dir():
        episodes += _prompt_episodes(study / PROMPT)
    config = read_json_object(run / "config.json") if (run / "config.json").exists() else {}
    return Study(
        path=study,
        spec=read_json_object(run / "spec.json") if (run / "spec.json").exists() else {},
        model=config.get("model") or {},
        summary=summary,
        episodes=episodes,
        frontier=frontier_points(episodes, "displacement_per_step"),
    )


def _prompt_episodes(prompt_run: Path) -> list[dict]:
    """The prompt run's episodes as conditions of their own ('prompt: quickly'), their style cleared
    so they pair with the comparison's unsteered episodes on (task, seed)."""
    return [
        {**e, "condition": f"prompt: {e['style']}", "condition_name": f"prompt: {e['style']}", "style": ""}
        for e in read_episodes(prompt_run)
        if e.get("error") is None
    ]


def _path_deviation(treated: list[dict], control: dict[tuple, dict]) -> list[float]:
    """Per pair: DTW between the steered and the unsteered end-effector path, in mm."""
    return [
        1000 * dtw_distance(np.asarray(e["eef_positions"]), np.asarray(control[pair_key(e)]["eef_positions"]))
        for e in treated
        if pair_key(e) in control
    ]


def _grasp_shift(treated: list[dict], control: dict[tuple, dict]) -> list[float]:
    """Per pair where both grasp: the steered minus the unsteered grasp onset, in points of the
    episode's length (rollouts.metrics.grasp_onset)."""
    shifts = [
        100 * (grasp_onset(e["actions"]) - grasp_onset(control[pair_key(e)]["actions"]))
        for e in treated
        if pair_key(e) in control and "actions" in e and "actions" in control[pair_key(e)]
    ]
    return [v for v in shifts if finite(v)]


def method_points(study: Study) -> tuple[list[MethodPoint], dict]:
    """Every point of the study's frontier with its collateral, and the comparison's summary."""
    by_point: dict[str, list[dict]] = {}
    for e in study.episodes:
        by_point.setdefault(e["condition"], []).append(e)
    control = {pair_key(e): e for e in by_point.get("unsteered", [])}
    vs_unsteered = {c["condition"]: c for c in study.summary["comparisons"] if c["baseline"] == "unsteered"}
    points = []
    for f in study.frontier:
        comp = vs_unsteered.get(f.point, {})
        speed, carry = comp.get("displacement_per_step") or {}, comp.get("peak_carry_height") or {}
        dtw, grasp = _path_deviation(by_point[f.point], control), _grasp_shift(by_point[f.point], control)
        points.append(
            MethodPoint(
                point=f.point,
                method=f.method,
                type=f.type,
                alpha=f.alpha,
                pairs=f.pairs,
                effect=f.effect,
                effect_ci=f.effect_ci95,
                p_adjusted=speed.get("p_adjusted"),
                # the prompt reference is not in the family: its own frontier correction decides
                significant=bool(speed["significant_adjusted"]) if "p_adjusted" in speed else f.significant,
                success_retained=f.success_retained,
                success_ci=f.success_retained_ci95,
                height_cm=100 * carry.get("mean_difference", math.nan),
                height_ci=tuple(100 * v for v in carry.get("difference_ci95", (math.nan, math.nan))),
                dtw_mm=float(np.mean(dtw)) if dtw else math.nan,
                dtw_ci=bootstrap_mean_ci(dtw),
                control=f.control,
                grasp_pp=float(np.mean(grasp)) if grasp else math.nan,
                grasp_ci=bootstrap_mean_ci(grasp),
            )
        )
    return points, study.summary


def sources_digest(sources: dict[str, str]) -> str:
    """One digest of a store's source files ({path: SHA-256}), by file name and bytes, so that two
    studies made of the same files in different folders show the same digest. (Two collections of
    the same demos can differ in bytes: equal datasets and attributes, differently compressed image
    chunks.)"""
    return named_digest((Path(path).name, sha) for path, sha in sources.items())


def inputs_line(acts: Path) -> str | None:
    """What a study's activation stores (its SAEs' data) were made of: per store, how many source
    files and their :func:`sources_digest`; None where the study keeps no stores."""
    parts = []
    for path in sorted(Path(acts).glob("*.h5")):
        with ActivationStore(path) as store:
            sources = (store.attrs.get("provenance") or {}).get("sources") or {}
        parts.append(f"{path.name} {len(sources)} file(s) `{sources_digest(sources)[:12]}`")
    if not parts:
        return None
    return (
        "- Inputs (each activation store's source files, digest of their names and SHA-256s): " + ", ".join(parts) + "."
    )


# ----- reading a frontier at a matched effect -------------------------------------------------------
def at_effect(points: Sequence[MethodPoint], target: float) -> dict[str, Any] | None:
    """A method's success retained, height change and path deviation at ``target`` % effect, linearly
    interpolated between two neighbouring alphas whose effects bracket it (where several pairs do, the
    one reached with the smaller push), each interval's bounds interpolated alike; None where no two
    neighbouring alphas bracket the target."""
    ordered = sorted(points, key=lambda p: p.alpha if p.alpha is not None else 0.0)
    brackets = [
        (low, high)
        for low, high in zip(ordered, ordered[1:])
        if min(low.effect, high.effect) <= target <= max(low.effect, high.effect)
    ]
    if not brackets:
        return None
    low, high = min(brackets, key=lambda pair: max(abs(pair[0].alpha or 0.0), abs(pair[1].alpha or 0.0)))
    w = 0.0 if high.effect == low.effect else (target - low.effect) / (high.effect - low.effect)

    def mix(a: float, b: float) -> float:
        return a + w * (b - a)

    def mix_ci(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
        return mix(a[0], b[0]), mix(a[1], b[1])

    return {
        "between": (low.point, high.point),
        "success_retained": mix(low.success_retained, high.success_retained),
        "success_ci": mix_ci(low.success_ci, high.success_ci),
        "height_cm": mix(low.height_cm, high.height_cm),
        "height_ci": mix_ci(low.height_ci, high.height_ci),
        "dtw_mm": mix(low.dtw_mm, high.dtw_mm),
        "dtw_ci": mix_ci(low.dtw_ci, high.dtw_ci),
        "grasp_pp": mix(low.grasp_pp, high.grasp_pp),
        "grasp_ci": mix_ci(low.grasp_ci, high.grasp_ci),
    }


def curves(points: Sequence[MethodPoint]) -> dict[str, list[MethodPoint]]:
    """The steering methods' points (controls and the prompt reference left out), by method."""
    out: dict[str, list[MethodPoint]] = {}
    for p in points:
        if not p.control and not p.method.startswith("prompt: "):
            out.setdefault(p.method, []).append(p)
    return out


# ----- geometry: each method's direction against the other concept's --------------------------------
#: Two methods whose directions have |cos| at least this are one direction (an SAE feature and its
#: decoded row): a rank correlation counts them once.
SAME_DIRECTION = 0.99


@dataclass
class Geometry:
    """Each steering method's residual-space direction and its |cos| with the other concept's."""

    directions: dict[str, np.ndarray]
    cosines: dict[str, float]

    def distinct(self, names: Sequence[str]) -> list[list[str]]:
        """``names`` grouped so that a group's directions are one (|cos| >= SAME_DIRECTION with its
        first member), in name order."""
        groups: list[list[str]] = []
        for name in sorted(names):
            home = next(
                (g for g in groups if abs_cos(self.directions[g[0]], self.directions[name]) >= SAME_DIRECTION), None
            )
            if home is None:
                groups.append([name])
            else:
                home.append(name)
        return groups


def direction_geometry(spec: dict) -> Geometry | None:
    """The steering methods' directions in a run's ``spec`` (vectors by their method, SAE features by
    their decoder row) and their |cos| with the other concept's (the ``other_vector`` condition's
    vectors); None where the spec has no other concept."""
    base = Path(spec.get("base_dir", "."))
    conditions = spec.get("conditions", [])
    other = next((c for c in conditions if c.get("type") == "other_vector"), None)
    if other is None:
        return None
    files: dict[str, Any] = {}  # each vectors file read once, however many conditions name it

    def direction_of(name: str, method: str) -> np.ndarray:
        if name not in files:
            files[name] = load_vectors(base / name)
        return np.asarray(files[name].methods[method].direction)

    reference = direction_of(other["vectors"], other.get("method", "residual"))
    directions = {}
    for c in conditions:
        if c.get("type") == "vector":
            directions[c["name"]] = direction_of(c["vectors"], c.get("method", "residual"))
        elif c.get("type") == "sae_feature":
            directions[c["name"]] = load_sae(base / c["sae"]).sae.W_dec[int(c["feature"])].detach().float().numpy()
    return Geometry(directions, {name: abs_cos(d, reference) for name, d in directions.items()})


# ----- SAE quality across seeds --------------------------------------------------------------------
def sae_quality(eval_dir: Path) -> dict[str, dict[str, list[float]]]:
    """{mode: {measure: [one value per seed]}} from ``<mode>_s<seed>.json`` evaluations."""
    out: dict[str, dict[str, list[float]]] = {}
    files = sorted(p for p in Path(eval_dir).glob("*.json") if EVAL_NAME.match(p.name))
    if not files:
        raise VlaSteerError(f"{eval_dir}: no SAE evaluations named <mode>_s<seed>.json (`vla-steer sae eval --out`)")
    for path in files:
        data = read_json_object(path)
        mode = EVAL_NAME.match(path.name)["mode"]
        m, fidelity = data["metrics"], data.get("action_fidelity") or {}
        row = out.setdefault(mode, {})
        for name, value in (
            ("explained variance", m["explained_variance"]),
            ("PCA at the same k", (data.get("pca") or {}).get("matched_explained_variance", math.nan)),
            ("L0", m["l0"]),
            ("dead share", m["dead_fraction"]),
            ("action fidelity (vs mean ablation)", fidelity.get("recovered_vs_mean", math.nan)),
        ):
            row.setdefault(name, []).append(float(value))
    return out


# ----- the page --------------------------------------------------------------------------------------
def _ci(value: float, ci: Sequence[float], fmt: str = "{:+.1f}") -> str:
    if not finite(value):
        return "n/a"
    text = fmt.format(value)
    return text + (f" [{fmt.format(ci[0])}, {fmt.format(ci[1])}]" if all(finite(v) for v in ci) else "")


def _pct(value: float, ci: Sequence[float]) -> str:
    return _ci(100 * value, [100 * v for v in ci], "{:.0f}") + " %" if finite(value) else "n/a"


def _p(value: Any) -> str:
    return f"{value:.2g}" if finite(value) else "-"


def _spread(values: list[float], fmt: str = "{:.3f}") -> str:
    values = [v for v in values if finite(v)]
    if not values:
        return "n/a"
    mean = fmt.format(float(np.mean(values)))
    return mean if len(values) == 1 else f"{mean} [{fmt.format(min(values))}, {fmt.format(max(values))}]"


def _points_table(points: Sequence[MethodPoint]) -> list[str]:
    lines = [
        "| method | alpha | pairs | speed change [95 % CI] | p_adj | success retained [95 % CI] "
        "| carry height change, cm [95 % CI] | path deviation (DTW), mm [95 % CI] | grasp onset change, points |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for p in sorted(points, key=lambda p: (p.control, p.method.startswith("prompt"), p.method, p.alpha or 0.0)):
        effect = _ci(p.effect, p.effect_ci) + " %"
        effect = f"**{effect}**" if p.significant else effect
        alpha = "" if p.alpha is None else f"{p.alpha:g}"
        lines.append(
            f"| {p.method} | {alpha} | {p.pairs} | {effect} | {_p(p.p_adjusted)} | "
            f"{_pct(p.success_retained, p.success_ci)} | {_ci(p.height_cm, p.height_ci)} | "
            f"{_ci(p.dtw_mm, p.dtw_ci, '{:.1f}')} | {_ci(p.grasp_pp, p.grasp_ci)} |"
        )
    return lines


def _matched_table(points: Sequence[MethodPoint]) -> tuple[list[str], dict[tuple[str, float], dict | None]]:
    lines = [
        "| method | target | success retained [95 % CI] | carry height change, cm | path deviation (DTW), mm "
        "| grasp onset change, points |",
        "|---|---|---|---|---|---|",
    ]
    read: dict[tuple[str, float], dict | None] = {}
    by_method = curves(points)
    for method, pts in sorted(by_method.items()):
        for target in MATCHED_EFFECTS:
            r = read[(method, target)] = at_effect(pts, target)
            if r is None:
                low, high = min(p.effect for p in pts), max(p.effect for p in pts)
                lines.append(
                    f"| {method} | {target:+.0f} % | not reached (its points span {low:+.1f} to {high:+.1f} %) | | | |"
                )
                continue
            lines.append(
                f"| {method} | {target:+.0f} % | {_pct(r['success_retained'], r['success_ci'])} | "
                f"{_ci(r['height_cm'], r['height_ci'])} | {_ci(r['dtw_mm'], r['dtw_ci'], '{:.1f}')} | "
                f"{_ci(r['grasp_pp'], r['grasp_ci'])} |"
            )
    return lines, read


def _answers(points: Sequence[MethodPoint], read: dict, geometry: Geometry | None) -> list[str]:
    """The verdicts, each a rule applied to the tables above (no number typed by hand)."""
    by_method = curves(points)
    lines = []
    for target in MATCHED_EFFECTS:
        reached = {m: r for (m, t), r in read.items() if t == target and r is not None}
        missed = sorted(m for m in by_method if read.get((m, target)) is None)
        if not reached:
            lines.append(f"- **{target:+.0f} % speed**: no method's frontier reaches it.")
            continue
        if len(reached) == 1:
            (only,) = reached
            lines.append(
                f"- **{target:+.0f} % speed**: only {only} reaches it ({100 * reached[only]['success_retained']:.0f} % "
                f"of success retained; not {', '.join(missed)}): no other method's collateral to compare."
            )
            continue
        best = max(reached, key=lambda m: reached[m]["success_retained"])
        # a difference between two methods is claimed only where their intervals do not overlap
        clearly_worse = sorted(
            m for m, r in reached.items() if m != best and r["success_ci"][1] < reached[best]["success_ci"][0]
        )
        text = (
            f"- **{target:+.0f} % speed**: reached by {', '.join(sorted(reached))}"
            + (f" (not by {', '.join(missed)})" if missed else "")
            + f". Most success retained: {best} ({100 * reached[best]['success_retained']:.0f} %)"
        )
        text += (
            f"; clearly worse (intervals apart): {', '.join(clearly_worse)}."
            if clearly_worse
            else "; the intervals of the others overlap it: no method is shown cleaner."
        )
        lines.append(text)
    lines.append(_efficacy_line(by_method))
    for p in points:
        if p.method.startswith("prompt: "):
            lines.append(
                f"- **The instruction itself** ({p.method}): {_ci(p.effect, p.effect_ci)} % speed, "
                f"{100 * p.success_retained:.0f} % of success retained: the reference a steering result is "
                "read against."
            )
    if geometry is not None and geometry.cosines:
        lines.append(_geometry_line(read, geometry))
    return lines


def _efficacy_line(by_method: dict[str, list[MethodPoint]]) -> str:
    """Per method, its largest speed-up that the declared family's correction keeps (the intended
    direction: positive alpha makes the robot faster), or that it has none."""
    parts = []
    for method, pts in sorted(by_method.items()):
        ups = [p for p in pts if p.significant and p.effect > 0 and (p.alpha or 0) > 0]
        if ups:
            best = max(ups, key=lambda p: p.effect)
            parts.append(
                f"{method} {best.effect:+.1f} % at alpha {best.alpha:g} "
                f"({100 * best.success_retained:.0f} % of success)"
            )
        else:
            parts.append(f"{method} none")
    return "- **Steering efficacy**, the largest speed-up kept after the correction: " + "; ".join(parts) + "."


#: Distinct directions needed at one matched effect before geometry can be said to predict function
#: (a rank correlation over fewer points says nothing).
MIN_METHODS_FOR_PREDICTION = 3


def _geometry_line(read: dict, geometry: Geometry) -> str:
    """|cos| with the other concept beside the off-target change at the first matched effect, and
    whether the distinct directions that reach it are enough to test whether one predicts the other
    (a method and another along the same direction count once: the first of them by name)."""
    target, cosines = MATCHED_EFFECTS[0], geometry.cosines
    text = "- **Geometry against function**: |cos| with the other concept's direction " + ", ".join(
        f"{m} {c:.2f}" for m, c in sorted(cosines.items())
    )
    reached = {m: r for (m, t), r in read.items() if t == target and r is not None and m in cosines}
    if reached:
        text += f"; carry-height change at {target:+.0f} % speed: " + ", ".join(
            f"{m} {_ci(r['height_cm'], r['height_ci'])} cm" for m, r in sorted(reached.items())
        )
    groups = geometry.distinct(list(reached))
    same = [" and ".join(g) for g in groups if len(g) > 1]
    if same:
        text += f" ({'; '.join(same)}: one direction, |cos| >= {SAME_DIRECTION} between them)"
    if len(groups) < MIN_METHODS_FOR_PREDICTION:
        return text + (
            f". {len(groups)} distinct direction(s) reach {target:+.0f} %: too few to test whether the geometric "
            "score predicts the functional one."
        )
    from scipy import stats

    names = [g[0] for g in groups]
    rho = stats.spearmanr([cosines[m] for m in names], [abs(reached[m]["height_cm"]) for m in names]).statistic
    return text + f". Rank correlation of |cos| with |height change| over these {len(names)} directions: {rho:+.2f}."


def _sae_table(eval_dir: Path) -> list[str]:
    quality = sae_quality(eval_dir)
    measures = list(next(iter(quality.values())))
    lines = [
        "### The SAEs (held-out residuals of every task; mean [min, max] over seeds)",
        "",
        "| mode | seeds | " + " | ".join(measures) + " |",
        "|---|---|" + "---|" * len(measures),
    ]
    for mode, row in sorted(quality.items()):
        seeds = len(next(iter(row.values())))
        cells = [_spread(row[m], "{:.1f}" if m == "L0" else "{:.3f}") for m in measures]
        lines.append(f"| {mode} | {seeds} | " + " | ".join(cells) + " |")
    return lines


def site_text(site: dict) -> str:
    """A condition's site in words: the residual after a block, at its positions and phase, or in an
    expert's denoising steps."""
    layer, positions = site.get("layer", "?"), site.get("positions", "?")
    if site.get("expert"):
        return (
            f"the {site['expert']} expert's residual after block {layer}, {positions} chunk positions, "
            f"denoising steps {site.get('steps', 'all')}"
        )
    return f"the residual after block {layer}, {positions} positions, {site.get('phase', '?')}"


def model_section(study: Study, points: Sequence[MethodPoint]) -> tuple[list[str], list[str]]:
    """(the section of one model's study, its answer lines), from its :func:`method_points`."""
    spec, model, name, summary = study.spec, study.model, study.title, study.summary
    pairs = max((p.pairs for p in points), default=0)
    lines = [
        f"## {name}",
        "",
        f"- Weights `{(model.get('weights_sha256') or '?')[:12]}`; site: {site_text(study.site)}.",
        f"- Held-out tasks {', '.join(spec.get('tasks', []))}; seeds from {spec.get('seed', '?')}, up to "
        f"{pairs} pairs per point (paired by task and seed with unsteered), "
        f"{spec.get('max_steps', '?')} steps at most.",
        *([line] if (line := inputs_line(study.path / STORES)) else []),
        "- " + family_sentence(summary.get("family")) + " Bold speed changes are rejected after it; the "
        "prompt reference is not in the family.",
    ]
    if (study.path / EVALS).is_dir():
        lines += ["", *_sae_table(study.path / EVALS)]
    matched, read = _matched_table(points)
    lines += ["", "### Every point", "", *_points_table(points)]
    lines += ["", "### Collateral at matched effect", "", *matched]
    answers = [f"**{name}**", "", *_answers(points, read, direction_geometry(spec))]
    return lines, answers


# ----- replication: one recipe on two sets of weights -----------------------------------------------
def _recipe(study: Study) -> tuple:
    """What makes two studies one recipe: the site and the tasks (their methods are matched by name)."""
    return site_text(study.site), tuple(study.spec.get("tasks", []))


def replication_pairs(studies: Sequence[Study]) -> list[tuple[Study, Study]]:
    """Pairs of studies that ran one recipe (the same site and tasks) on other weights, in the order
    given; their shared methods are compared."""
    return [
        (a, b)
        for i, a in enumerate(studies)
        for b in studies[i + 1 :]
        if _recipe(a) == _recipe(b) and a.model.get("weights_sha256") != b.model.get("weights_sha256")
    ]


def _by_push(points: Sequence[MethodPoint]) -> dict[tuple[str, int], MethodPoint]:
    """Each steering point keyed by its method and the rank of its alpha (the k-th push: a study's
    alphas give every method the same pushes, so ranks match across weights where values do not)."""
    out = {}
    for method, pts in curves(points).items():
        for rank, p in enumerate(sorted(pts, key=lambda p: p.alpha or 0.0)):
            out[(method, rank)] = p
    return out


def _overlap(a: Sequence[float], b: Sequence[float]) -> bool:
    return a[0] <= b[1] and b[0] <= a[1]


def replication_section(
    a: Study, points_a: Sequence[MethodPoint], b: Study, points_b: Sequence[MethodPoint]
) -> tuple[list[str], str]:
    """(the table of every point both studies ran, side by side, and the answer line). Two points
    agree where their speed-change intervals overlap: a lenient rule (overlap does not show them
    equal), so a disagreement is the finding to read."""
    first, second = _by_push(points_a), _by_push(points_b)
    shared = sorted(set(first) & set(second))
    lines = [
        f"## Replication: {a.title} and {b.title}",
        "",
        f"One recipe on two sets of weights (`{(a.model.get('weights_sha256') or '?')[:12]}`, "
        f"`{(b.model.get('weights_sha256') or '?')[:12]}`): the same site, methods, pushes, tasks and seeds; "
        "each method's directions derived on each model. Push k is the k-th alpha of a method in both "
        "(the values differ where a direction's norm does). Agree: the two speed-change intervals overlap.",
        "",
        f"| method | push | alphas | {a.title} speed change | {b.title} speed change | success retained | agree |",
        "|---|---|---|---|---|---|---|",
    ]
    disagree = []
    for key in shared:
        p, q = first[key], second[key]
        agree = _overlap(p.effect_ci, q.effect_ci)
        if not agree:
            disagree.append(f"{key[0]} push {key[1] + 1}")
        lines.append(
            f"| {key[0]} | {key[1] + 1} | {p.alpha:g} / {q.alpha:g} | {_ci(p.effect, p.effect_ci)} % | "
            f"{_ci(q.effect, q.effect_ci)} % | {100 * p.success_retained:.0f} / {100 * q.success_retained:.0f} % | "
            f"{'yes' if agree else '**no**'} |"
        )
    answer = (
        f"- **Replication** ({a.title} against {b.title}): {len(shared) - len(disagree)} of {len(shared)} points "
        "agree (overlapping speed-change intervals)"
        + (f"; they disagree at {', '.join(disagree)}." if disagree else ".")
    )
    return lines, answer


def load_studies(studies: Sequence[Path | str | Study]) -> list[Study]:
    """Each study read once (one already read is kept as it is)."""
    if not studies:
        raise VlaSteerError("findings: name at least one study directory (comparison/, prompt/, eval/)")
    return [s if isinstance(s, Study) else load_study(s) for s in studies]


def functional_section(result: dict) -> tuple[list[str], list[str]]:
    """A functional-entanglement run's section (its ``functional.json``, :func:`load_functional`) and its
    answers, one per method: whether |cos| ranks the interference, and the largest interference."""
    run = result["run"]
    label = functional_label(result)
    lines = [
        f"## Functional entanglement: {label}",
        "",
        f"From `{run}` ({result['episodes']} episodes; `benchmarks/functional_entanglement/build.sh` makes the run, "
        "`vla-steer functional` reads it). Each concept's direction is steered at the same site and every "
        "concept's behaviour is read on the tasks where it can move, paired by seed with unsteered.",
        "",
        *functional_markdown(result).rstrip().splitlines(),
    ]
    return lines, [_functional_answer(result, label, method) for method in result["methods"]]


def _functional_model(result: dict) -> str:
    return result.get("model") or Path(result["run"]).name


def functional_label(result: dict) -> str:
    """The run's model and its methods (``tiny-vla-default-residual``): its section's and figure's name."""
    return "-".join([_functional_model(result), *result["methods"]])


def _functional_answer(result: dict, label: str, method: str) -> str:
    question = f"- **Does |cos| predict functional interference ({label}, {method} directions)?**"
    ranked = [(float(alpha), p) for alpha, p in result["prediction"][method].items() if p["pairs"] >= 4]
    if not ranked:
        return f"{question} Not testable here: fewer than four pairs have a read-out its own direction moves."
    alpha, prediction = max(ranked, key=lambda item: item[0])
    predicts = finite(prediction["spearman"]) and prediction["spearman"] > 0 and prediction["p"] < 0.05
    text = (
        f"{question} {'Yes' if predicts else 'No'}: at alpha {alpha:g}, Spearman {prediction['spearman']:+.2f} "
        f"(p {prediction['p']:.2g}) between |cos| and |interference| over the {prediction['pairs']} ordered pairs "
        "whose read-out its own direction moves (rule: yes when rho > 0 at p < 0.05)."
    )
    cross = [
        n
        for n in result["normalised"]
        if n["method"] == method and n["alpha"] == alpha and n["steered"] != n["readout"] and finite(n["value"])
    ]
    if cross:
        top = max(cross, key=lambda n: abs(n["value"]))
        cos = next(g["E"] for g in result["geometry"][method] if set(g["pair"]) == {top["steered"], top["readout"]})
        moved = _ci(top["value"], top["ci95"], "{:+.2f}")
        text += (
            f" The largest: steering {top['steered']} moves {top['readout']}'s read-out by {moved} of "
            f"{top['readout']}'s own effect, where their |cos| is {cos:.2f}."
        )
    return text


def methods_compared(results: Sequence[dict]) -> list[str]:
    """Every functional run's methods side by side (each at its strongest alpha): the answer to which
    directions steer their own concept with the least interference."""
    if not results:
        return []
    rows = [
        summary_row({**summary, "method": f"{_functional_model(result)}: {summary['method']}"})
        for result in results
        for summary in (method_summary(result, method) for method in result["methods"])
    ]
    return [
        "",
        "- **Which directions steer their own concept with the least interference?** Each functional run's "
        "methods at their strongest alpha (counts after each run's correction; the largest off-target "
        "change as a share of the read-out's own effect by the same method):",
        "",
        *SUMMARY_HEADER,
        *rows,
    ]


def findings_markdown(studies: Sequence[Path | str | Study], functional: Sequence[dict] = ()) -> str:
    """The page: the question, what every number means, one section per model's study directory
    (``comparison/``, optionally ``prompt/`` and ``eval/``), one per functional-entanglement result
    (:func:`functional_section`), and the answers."""
    loaded = load_studies(studies)
    sections, answers = [], []
    points = {id(study): method_points(study)[0] for study in loaded}
    for study in loaded:
        section, answer = model_section(study, points[id(study)])
        sections += ["", *section]
        answers += ["", *answer]
    for a, b in replication_pairs(loaded):
        section, answer = replication_section(a, points[id(a)], b, points[id(b)])
        sections += ["", *section]
        answers += ["", answer]
    for result in functional:
        section, answer = functional_section(result)
        sections += ["", *section]
        answers += ["", *answer]
    answers += methods_compared(functional)
    command = " ".join(str(s.path) for s in loaded) + "".join(f" --functional {r['run']}" for r in functional)
    lines = [
        "# Findings: do VLA-fine-tuned SAE features steer more cleanly than raw directions?",
        "",
        f"Generated by `vla-steer findings {command} --out FILE` from the runs "
        "(`benchmarks/paper_question/build.sh STUDY` makes each study); no number on this page is typed by hand.",
        "",
        "The paper behind this toolkit measured geometry only (cosine similarity between concept "
        "directions) and left open whether its encoder-only SAE (a dictionary pretrained on the base "
        "language model, decoder frozen, encoder fine-tuned on VLA residuals) steers a policy, and whether "
        "it steers more cleanly than raw directions. Its two hypotheses: SAE features are more "
        "disentangled (lower |cos| between concepts), and they steer more efficiently. Here every method "
        "steers one concept (speed, the instruction's 'quickly') at the site where patching finds it read, "
        "in closed loop, at the same pushes (alpha times the residual direction's norm), and its collateral "
        "is read at matched effect."
        + (
            " The functional-entanglement sections test the paper's reading of |cos| as entanglement: "
            "five concepts' directions are steered at one site and every concept's behaviour is read, so the "
            "interference a push causes stands beside the geometry of the same directions; a run may steer "
            "several methods' directions (the residual mean difference, an SAE's decoded features) at the "
            "same pushes, and the last answer sets them side by side."
            if functional
            else ""
        ),
        "",
        "How to read the tables: speed change is the relative change of displacement per step against "
        "unsteered on the same seeds (bootstrap 95 % interval over pairs); success retained is steered over "
        "unsteered successes on the same seeds; carry height is the paired change of the peak height while "
        "carrying (bowl tasks only); path deviation is the DTW distance between the steered and the paired "
        "unsteered end-effector path; grasp onset change is the paired shift of the step that closes the "
        "gripper, as a share of each episode's length (points; pairs where both grasp), so a faster episode "
        "that grasps at the same point of its task reads 0. At matched effect, each method's frontier is read"
        " at the same speed change, interpolated between two neighbouring alphas that bracket it (the "
        "interval bounds interpolated alike, an approximation); a method whose points never reach the target "
        "says so. Alpha is each condition's own value (an SAE feature's clamp value, a cluster's override "
        "value); every direction's alphas give the same pushes in the residual stream.",
        *sections,
        "",
        "## The answer",
        *answers,
    ]
    return "\n".join(lines) + "\n"


def figure_path(out: Path | str) -> Path:
    """Where the page's frontier figure goes: ``figures/<page stem>_frontier.png`` beside the page."""
    out = Path(out)
    return out.parent / "figures" / f"{out.stem}_frontier.png"


#: Frontier panels side by side before the figure wraps to another row.
PANELS_PER_ROW = 2


def frontier_panels(studies: Sequence[Study], png: Path) -> Path:
    """One frontier panel per study (speed change against success retained, the prompt reference
    among the curves), PANELS_PER_ROW side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(len(studies), PANELS_PER_ROW)
    rows = -(-len(studies) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(9.5 * cols, 5.5 * rows), squeeze=False)
    for ax in axes.flat[len(studies) :]:
        ax.set_visible(False)
    results = [result_of(study.frontier, "displacement_per_step", study.path / COMPARISON) for study in studies]
    methods = sorted({p["method"] for result in results for p in result["points"] if not p["control"]})
    palette = plt.get_cmap("tab20").colors
    colors = {method: palette[i % len(palette)] for i, method in enumerate(methods)}  # one colour per method
    for ax, study, result in zip(axes.flat, studies, results):
        draw_frontier(ax, result, title=f"{study.title}: speed frontier", colors=colors)
    fig.tight_layout()
    return save_figure(fig, png, dpi=90, bbox_inches="tight")


def write_findings(studies: Sequence[Path | str], out: Path | str, functional: Sequence[Path | str] = ()) -> Path:
    """The page (its frontier figure, :func:`figure_path`, and each functional run's figure beside it),
    written atomically. The functional runs are read first: a missing or stale result stops it at once."""
    results = [{**load_functional(run), "run": str(run)} for run in functional]
    labels = [functional_label(result) for result in results]
    if len(set(labels)) < len(labels):
        raise VlaSteerError(
            f"findings --functional: two runs have the same model and methods ({', '.join(labels)}); "
            "their sections and figures would share a name"
        )
    loaded = load_studies(studies)
    text = findings_markdown(loaded, results)
    png = frontier_panels(loaded, figure_path(out))
    relative = png.relative_to(Path(out).parent).as_posix()
    text = text.replace("\n## ", f"\n![each model's speed frontier]({relative})\n\n## ", 1)
    for result, model in zip(results, labels):
        figure = png.parent / f"{Path(out).stem}_functional_{model}.png"
        with atomic_path(figure) as tmp:
            shutil.copyfile(Path(result["run"]) / FUNCTIONAL_PNG, tmp)
        heading = f"## Functional entanglement: {model}\n"
        image = f"![{model}: |cos| beside the interference]({figure.relative_to(Path(out).parent).as_posix()})"
        text = text.replace(heading, f"{heading}\n{image}\n", 1)
    write_text_atomic(out, text)
    return Path(out)
