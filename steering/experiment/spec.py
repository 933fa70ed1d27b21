"""Experiment specs: a YAML file naming a model, tasks, episodes and conditions, and its grid.

Every condition expands into grid points (alpha x cluster size ...). Episode i of a task starts from
seed ``seed + i`` under every point, so any two conditions are compared pair by pair
(:mod:`steering.experiment.run`). What each key may hold is checked by
:mod:`steering.experiment.validation`.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from interp.models import SHIPPED_CHECKPOINTS, checkpoint_path
from vla_steer.errors import VlaSteerError

SPEC_KEYS = {
    "model",
    "env",
    "tasks",
    "styles",
    "episodes",
    "seed",
    "max_steps",
    "conditions",
    "gifs",
    "image_size",
    "family",
    "name",
    "base_dir",
}
#: Where in a two-expert policy a vector acts: ``expert`` (the layer group, e.g. pi0.5's knowledge or
#: action expert), ``site`` (resid, attn or mlp), ``steps`` (denoising steps: all, first:K or a list)
#: and ``chunk`` (the chunk positions); see interp.interventions.DenoisingWindow.
EXPERT_KEYS = ("expert", "site", "steps", "chunk")
#: A feedback_vector's controller (steering.feedback.SpeedFeedback): the speed it holds, as a ratio of
#: the unsteered ``reference`` (metres per step), its gains, its clamp, its measuring window and how
#: often it updates, and the speed below which it does not push (gate).
FEEDBACK_KEYS = ("reference", "target_ratio", "alpha_max", "kp", "ki", "kd", "window", "alpha_init", "every", "gate")
CONDITION_KEYS = {
    "unsteered": {"name", "type"},
    "neurons": {"name", "type", "clusters", "alpha", "sizes", "positions", "phase"},
    "random_neurons": {"name", "type", "clusters", "alpha", "sizes", "positions", "phase", "seed", "matched_to"},
    "vector": {"name", "type", "vectors", "method", "alpha", "layer", "positions", "phase", *EXPERT_KEYS},
    "sae_feature": {
        "name",
        "type",
        "sae",
        "feature",
        "alpha",
        "layer",
        "positions",
        "phase",
        "expert",
        "steps",
        "chunk",
    },
    # a direction of the named vectors' norm, drawn at random (seeded): the same-site control
    "random_vector": {
        "name",
        "type",
        "vectors",
        "method",
        "alpha",
        "layer",
        "positions",
        "phase",
        "seed",
        "matched_to",
        *EXPERT_KEYS,
    },
    # another concept's direction at a vector condition's site, scaled to that condition's norm: the
    # different-concept control (is the effect the concept's, or any push of that size there?)
    "other_vector": {
        "name",
        "type",
        "vectors",
        "method",
        "norm_of",
        "norm_method",
        "alpha",
        "layer",
        "positions",
        "phase",
        "matched_to",
        *EXPERT_KEYS,
    },
    # a vector whose alpha a controller sets each step from the episode's speed (steering.feedback)
    "feedback_vector": {
        "name",
        "type",
        "vectors",
        "method",
        "layer",
        "positions",
        "phase",
        *EXPERT_KEYS,
        *FEEDBACK_KEYS,
    },
    # a steering spec file (steering.experiment.validation.load_steer_spec), read into the condition it holds
    "spec": {
        "name",
        "type",
        "file",
        "alpha",
        "layer",
        "positions",
        "phase",
        "steps",
        "chunk",
        "reference",
        "target_ratio",
    },
}
#: Old key names still read, with a FutureWarning: condition type -> {old: new}.
RENAMED_KEYS = {"sae_feature": {"value": "alpha"}}


class SpecError(VlaSteerError):
    """An experiment spec with an unknown key, condition type or value."""


@dataclass(frozen=True)
class GridPoint:
    """One concrete condition: its type and the parameters that define the intervention."""

    condition: str
    type: str
    params: tuple[tuple[str, Any], ...] = ()

    @property
    def id(self) -> str:
        grid = [f"{k}={v}" for k, v in self.params if k in _GRID_KEYS]
        return self.condition + "@" + ",".join(grid) if grid else self.condition  # feedback_vector: no grid

    def param(self, key: str, default: Any = None) -> Any:
        return dict(self.params).get(key, default)


_GRID_KEYS = ("alpha", "size")


@dataclass
class ExperimentSpec:
    model: str
    tasks: list[str]
    conditions: list[dict]
    env: str = "tabletop"
    styles: list[str] = field(default_factory=lambda: [""])
    episodes: int = 10
    seed: int = 0
    max_steps: int = 400
    gifs: int = 2
    image_size: int | None = None
    name: str = "experiment"
    family: dict | None = None  # the tests corrected together (rollouts.multiple_tests); None: the default
    base_dir: str = "."  # relative paths in the spec resolve against the spec's folder

    def grid(self) -> list[GridPoint]:
        return [
            point for condition in resolve_matched_controls(self.conditions) for point in expand_condition(condition)
        ]

    def resolve(self, path: str) -> str:
        """A path of the spec (:func:`resolve_spec_path` against its folder)."""
        return resolve_spec_path(self.base_dir, path)


def resolve_spec_path(base_dir: str | Path, path: str) -> str:
    """A path a spec names: absolute as is; relative against the spec's folder ``base_dir``; a
    shipped checkpoint's name (``tiny-vla-default``, ``base-lm``) when no such file is there."""
    p = Path(path)
    if p.is_absolute() or path in ("random", "expert"):
        return str(p)
    local = Path(base_dir) / p
    if not local.exists() and path in SHIPPED_CHECKPOINTS:
        return str(checkpoint_path(path))
    return str(local)


# ----- matched random controls (rollouts.metrics.matched_random_controls pairs neuron ones) ---------
#: What a `random_neurons` condition with `matched_to: X` takes from neurons condition X.
MATCHED_KEYS = ("clusters", "alpha", "sizes", "positions", "phase")
#: Where a vector condition acts and how strongly: what its controls take from it.
_VECTOR_SITE_KEYS = ("alpha", "layer", "positions", "phase", *EXPERT_KEYS)
#: Per control type: the type it is matched to and the keys it takes from that condition.
MATCHED_CONTROLS = {
    "random_neurons": ("neurons", MATCHED_KEYS),
    "random_vector": ("vector", ("vectors", "method", *_VECTOR_SITE_KEYS)),
    "other_vector": ("vector", (*_VECTOR_SITE_KEYS, "norm_of", "norm_method")),
}
#: Keys a control takes from its target under another name: the other_vector's norm comes from the
#: target's direction, while its own ``vectors`` and ``method`` name the other concept's.
MATCHED_RENAMES = {"other_vector": {"vectors": "norm_of", "method": "norm_method"}}


def resolve_matched_controls(conditions: list) -> list:
    """Conditions with every ``random_neurons`` + ``matched_to: X`` given X's clusters file,
    alpha, sizes, positions and phase: one random set per point of X, with X's per-layer counts
    (its own ``seed``); every ``random_vector`` + ``matched_to: X`` given vector condition X's
    vectors file, method, alpha, layer, positions and phase (a random direction of X's norm at X's
    site); and every ``other_vector`` + ``matched_to: X`` X's site and alpha, and X's direction as
    ``norm_of``. The spec as written is kept; this is what its grid expands."""
    named: dict[str, list[dict]] = {}
    for condition in conditions:
        if isinstance(condition, dict):
            named.setdefault(str(condition.get("name", condition.get("type"))), []).append(condition)
    out = []
    for condition in conditions:
        kind = condition.get("type") if isinstance(condition, dict) else None
        if kind in MATCHED_CONTROLS and "matched_to" in condition:
            target_type, keys = MATCHED_CONTROLS[kind]
            name, target = condition.get("name", kind), condition["matched_to"]
            candidates = sorted(n for n, cs in named.items() if any(c.get("type") == target_type for c in cs))
            found = named.get(str(target), [])
            if not isinstance(target, str) or not found or found[0].get("type") != target_type:
                raise SpecError(
                    f"condition {name!r}: matched_to {target!r} must name a {target_type} condition; "
                    f"the spec's {target_type} conditions: {', '.join(candidates) or 'none'}"
                )
            if len(found) > 1:
                raise SpecError(
                    f"condition {name!r}: matched_to {target!r} is ambiguous: {len(found)} conditions have that name"
                )
            given = [k for k in keys if k in condition]
            if given:
                raise SpecError(
                    f"condition {name!r}: matched_to {target!r} takes {', '.join(keys)} from "
                    f"{target!r}; remove {', '.join(map(repr, given))}"
                )
            target_keys = {MATCHED_RENAMES.get(kind, {}).get(k, k): v for k, v in found[0].items()}
            condition = {**condition, **{k: target_keys[k] for k in keys if k in target_keys}}
        out.append(condition)
    return out


def _check_keys(mapping: dict, valid: set[str], where: str) -> None:
    unknown = sorted(set(mapping) - valid)
    if unknown:
        raise SpecError(
            f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; valid keys: {', '.join(sorted(valid))}"
        )


def expand_condition(condition: dict) -> list[GridPoint]:
    """A condition with lists of alpha / sizes -> one GridPoint per combination."""
    if not isinstance(condition, dict) or "type" not in condition:
        raise SpecError(
            f"condition {condition!r}: expected a mapping with a 'type' (one of {', '.join(CONDITION_KEYS)})"
        )
    kind = condition["type"]
    if kind not in CONDITION_KEYS:
        raise SpecError(
            f"condition {condition.get('name', kind)!r}: unknown type {kind!r}; "
            f"valid types: {', '.join(CONDITION_KEYS)}"
        )
    _check_keys(condition, CONDITION_KEYS[kind], f"condition {condition.get('name', kind)!r}")
    name = str(condition.get("name", kind))
    fixed = {k: v for k, v in condition.items() if k not in ("name", "type", "alpha", "sizes")}
    axes = {"alpha": condition.get("alpha"), "size": condition.get("sizes")}
    axes = {k: (v if isinstance(v, list) else [v]) for k, v in axes.items() if v is not None}
    points = []
    for combo in itertools.product(*axes.values()) if axes else [()]:
        params = {**fixed, **dict(zip(axes, combo))}
        points.append(GridPoint(name, kind, tuple(sorted(params.items()))))
    return points
