"""Steering spec files: write one for a direction, pick its alpha off a tuning sweep, check a preset.

A steering spec file (read by :func:`steering.experiment.validation.load_steer_spec`; ``vla-steer evaluate --steer``,
experiment conditions ``{type: spec, file: ...}``) names one intervention: its ``type``, the
direction file, ``method``, ``layer``, ``positions``, ``phase`` and ``alpha``, and the ``model`` it
was derived on with that model's ``weights_sha256``, so a preset that belongs to another checkpoint
is told apart (:func:`check_preset`).

:func:`choose_alpha` reads an experiment run that swept the direction's alpha (a ``spec`` or
``vector`` condition with a list of alphas, beside ``unsteered``) and picks, among the alphas that
keep success at least ``min_success`` of unsteered's and whose effect reaches the goal (relative
change of displacement per step, or metres of peak height) the one that keeps the most success
(ties: the smallest |alpha|); when none reaches the goal, the one closest to it. The rule and the
numbers it saw are written into the spec.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from interp.adapters.inspect import load_adapter
from interp.models import resolve_model
from rollouts.runner import model_identity
from steering.experiment.report import check_run_dir
from steering.experiment.validation import load_steer_spec
from steering.vectors import expert_stack, load_vectors
from vla_steer.errors import ALLOW_MISMATCH, VlaSteerError, refuse_mismatch
from vla_steer.files import read_json_object, write_text_atomic

#: Metrics an alpha can be chosen on, and whether their goal is a relative change.
METRICS = {"displacement_per_step": True, "peak_height": False, "peak_carry_height": False}


def _effect(point: dict[str, Any], base: dict[str, Any], metric: str) -> float:
    change = point[metric] - base[metric]
    return change / base[metric] if METRICS[metric] else change


def sweep_conditions(run: Path | str) -> dict[str, dict[str, Any]]:
    """The condition summaries of a finished experiment run (its summary.json), what
    :func:`choose_alpha` reads; VlaSteerError naming the file where they are missing or malformed."""
    check_run_dir(run, episodes=False)  # summary.json holds what is read
    path = Path(run) / "summary.json"
    conditions = read_json_object(
        path, missing=f"{path} not found: expected a finished `vla-steer experiment run` directory"
    ).get("conditions", {})
    if not isinstance(conditions, dict) or not all(isinstance(s, dict) for s in conditions.values()):
        raise VlaSteerError(f"{path}: key 'conditions' is not an object of condition summaries")
    return conditions


def choose_alpha(run: Path | str, condition: str, metric: str, goal: float, min_success: float = 0.8) -> dict[str, Any]:
    """{alpha, reason, sweep}: the alpha of ``condition`` in experiment ``run`` chosen by the rule
    of the module docstring; ``sweep`` lists every alpha's effect and success ratio."""
    if metric not in METRICS:
        raise VlaSteerError(f"--metric {metric!r}: expected one of {', '.join(METRICS)}")
    conditions = sweep_conditions(run)
    path = Path(run) / "summary.json"
    base = conditions.get("unsteered")
    points = {p: s for p, s in conditions.items() if p.split("@")[0] == condition and "alpha" in s.get("params", {})}
    if base is None or not points:
        raise VlaSteerError(
            f"{path}: needs an 'unsteered' condition and a swept condition {condition!r}; it has "
            f"{', '.join(sorted(conditions))}"
        )
    sweep = []
    for s in points.values():
        ratio = s["success_rate"] / base["success_rate"] if base["success_rate"] > 0 else math.nan
        sweep.append(
            {
                "alpha": float(s["params"]["alpha"]),
                "effect": round(_effect(s, base, metric), 4),
                "success_ratio": round(ratio, 3),
                "episodes": s["episodes"],
            }
        )
    sweep.sort(key=lambda r: abs(r["alpha"]))
    kept = [r for r in sweep if r["success_ratio"] >= min_success]
    if not kept:
        raise VlaSteerError(
            f"{path}: no alpha of {condition!r} keeps success >= {min_success:.0%} of unsteered's "
            f"({[(r['alpha'], r['success_ratio']) for r in sweep]})"
        )
    sign = 1.0 if goal >= 0 else -1.0
    reached = [r for r in kept if sign * r["effect"] >= sign * goal]
    if reached:
        chosen = max(reached, key=lambda r: (r["success_ratio"], -abs(r["alpha"])))
        how = "of the alphas reaching the goal, the one keeping the most success"
    else:
        chosen, how = max(kept, key=lambda r: sign * r["effect"]), "no alpha reached the goal: the closest"
    reason = (
        f"{how} on {path.parent} ({metric} {chosen['effect']:+.3g} vs goal {goal:+g}, success "
        f"{chosen['success_ratio']:.0%} of unsteered's, min {min_success:.0%})"
    )
    return {"alpha": chosen["alpha"], "reason": reason, "sweep": sweep}


def write_steer_spec(
    out: Path | str,
    vectors: Path | str,
    model: str,
    alpha: float,
    *,
    method: str = "residual",
    positions: str | None = None,
    phase: str = "every_step",
    command: str | None = None,
    choice: dict[str, Any] | None = None,
    allow_mismatch: bool = False,
) -> Path:
    """A steering spec YAML for ``vectors`` (stored relative to ``out``'s folder) on ``model``. A
    vectors file whose metadata records another model's ``weights_sha256`` is refused unless
    ``allow_mismatch`` (then the spec's description says so)."""
    import os

    import yaml

    out, vectors = Path(out), Path(vectors)
    loaded = load_vectors(vectors)
    if method not in loaded.methods or loaded.methods[method].space != "residual":
        raise VlaSteerError(f"{vectors}: no residual-space method {method!r}; it has {', '.join(loaded.methods)}")
    digest = model_identity(resolve_model(model))["weights_sha256"]
    recorded = loaded.metadata.get("weights_sha256")
    if recorded and recorded != digest:
        refuse_mismatch(
            f"--vectors {vectors}",
            f"model {loaded.metadata.get('model', '(unnamed)')!r} (weights_sha256 {str(recorded)[:12]}...)",
            f"--model {model} has weights_sha256 {str(digest)[:12]}...",
            allow_mismatch,
        )
    notes = [f"Written by: {command}"] if command else []
    if allow_mismatch:
        notes.append(f"{ALLOW_MISMATCH}: the vectors were derived on {loaded.metadata.get('model', 'another model')}")
    if choice is not None:
        notes.append(f"alpha: {choice['reason']}; sweep {json.dumps(choice['sweep'])}")
    spec = {
        "type": "vector",
        "vectors": os.path.relpath(vectors.resolve(), out.resolve().parent),
        "method": method,
        "layer": int(loaded.layer),
        # a direction read in one expert's denoising passes goes back there (site-vectors --expert)
        **{key: loaded.metadata[key] for key in ("expert", "steps") if key in loaded.metadata},
        "positions": positions or loaded.metadata.get("positions", "all"),
        "phase": phase,
        "alpha": float(alpha),
        "model": model,
        "weights_sha256": digest,
        "description": "\n".join(notes),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    return write_text_atomic(out, yaml.safe_dump(spec, sort_keys=False, width=100))


def check_preset(path: Path | str) -> list[str]:
    """What does not fit between a steering spec and the model it names: the direction's width vs
    the model's d_model, its layer vs the model's layer count, the recorded digest vs the model's
    weights. [] when it fits."""
    condition = load_steer_spec(path)
    meta = condition["_steer_spec"]
    if "model" not in meta:
        return [f"{path}: names no model"]
    model = resolve_model(meta["model"])
    config = _widths(model, condition.get("expert"))
    vectors = load_vectors(condition["vectors"])
    direction = vectors.methods[condition.get("method", "residual")].direction
    layer = int(condition.get("layer", vectors.layer))
    problems = []
    if len(direction) != int(config["d_model"]):
        problems.append(f"{path}: direction width {len(direction)} != d_model {config['d_model']} of {model}")
    if not 0 <= layer < int(config["n_layers"]):
        problems.append(f"{path}: layer {layer} outside the {config['n_layers']} layers of {model}")
    digest = model_identity(model)["weights_sha256"]
    for where, recorded in (
        ("spec", meta.get("weights_sha256")),
        ("direction file", vectors.metadata.get("weights_sha256")),
    ):
        if recorded != digest:
            problems.append(
                f"{path}: the {where} records weights_sha256 {recorded}, {model} has {digest}: rerun "
                "the recorded command (PROVENANCE.md) and reship the preset"
            )
    return problems


def _widths(model: Path, expert: str | None = None) -> dict[str, int]:
    """{d_model, n_layers} of a model directory (of its layer group ``expert`` where one is named):
    its config.json, else the loaded adapter's."""
    config_file = model / "config.json"
    config = read_json_object(config_file) if config_file.is_file() and expert is None else {}
    if "d_model" in config and "n_layers" in config:
        return {"d_model": int(config["d_model"]), "n_layers": int(config["n_layers"])}
    adapter = load_adapter(model)
    stack = adapter if expert is None else expert_stack(adapter, expert)
    return {"d_model": int(stack.d_model), "n_layers": int(stack.n_layers)}
