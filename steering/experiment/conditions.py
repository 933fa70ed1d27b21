"""The intervention each experiment condition stands for, and steering spec files as interventions.

A grid point (:class:`steering.experiment.spec.GridPoint`) of type neurons, random_neurons, vector,
random_vector, other_vector, feedback_vector or sae_feature names files (a clusters YAML, a vectors
file, an SAE directory); they are read here and turned into the :mod:`interp.interventions` that
hooks apply.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path
from typing import Any, ContextManager

import numpy as np
import torch

from interp.adapters.loader import load_policy
from interp.interventions import (
    DenoisingWindow,
    FeedbackVectorAdd,
    NeuronOverride,
    SAEFeature,
    VectorAdd,
    parse_steps,
)
from interp.protocol import VLAAdapter
from interp.token_space import load_cluster, random_like
from sae.io import load_sae
from steering.directions import random_direction
from steering.experiment.spec import (
    FEEDBACK_KEYS,
    ExperimentSpec,
    GridPoint,
    SpecError,
    expand_condition,
)
from steering.experiment.validation import (
    STEER_FILE_KEYS,
    check_steer_spec_model,
    load_steer_spec,
)
from steering.feedback import SpeedFeedback
from steering.vectors import load_vectors
from vla_steer.errors import VlaSteerError
from vla_steer.files import tree_sha256


def condition_context(policy: Any, point: GridPoint, spec: ExperimentSpec):
    """The intervention a grid point stands for, as a context manager around one episode."""

    if point.type == "unsteered":
        return nullcontext()
    return condition_intervention(policy, point, spec.resolve)


_POINT_NEEDS = {
    "neurons": ("clusters", "alpha"),
    "random_neurons": ("clusters", "alpha"),
    "vector": ("vectors", "alpha"),
    "random_vector": ("vectors", "alpha"),
    "other_vector": ("vectors", "norm_of", "alpha"),
    "sae_feature": ("sae", "feature", "alpha", "layer"),
    "feedback_vector": ("vectors", "reference", "target_ratio", "alpha_max"),
}


def condition_intervention(adapter: VLAAdapter, point: Any, resolve: Callable[[str], str]) -> ContextManager[Any]:
    """The intervention an experiment grid point names (types: neurons, random_neurons, vector,
    random_vector, other_vector, feedback_vector, sae_feature); relative paths go through ``resolve``."""
    kind = point.type
    positions, phase = point.param("positions", "all"), point.param("phase", "every_step")
    missing = [key for key in _POINT_NEEDS.get(kind, ()) if point.param(key) is None]
    if missing:  # steering.experiment.validation.validate_spec reports these before any episode
        raise VlaSteerError(f"condition {point.condition!r} ({kind}) lacks {', '.join(map(repr, missing))}")
    if kind in ("neurons", "random_neurons"):
        cluster = load_cluster(resolve(point.param("clusters")), adapter)
        size = point.param("size")
        if size is not None:  # the N members most similar to the concept
            ranked = sorted(cluster.neurons, key=lambda n: -(n.cosine if n.cosine is not None else 0.0))
            cluster = type(cluster)(
                cluster.concept,
                cluster.method,
                ranked[: int(size)],
                cluster.model,
                cluster.parameters,
                cluster.seed,
                cluster.provenance,
            )
        if kind == "random_neurons":
            cluster = random_like(cluster, int(point.param("seed", 0)))
        return NeuronOverride.from_cluster(cluster, float(point.param("alpha")), positions, phase).apply(adapter)
    if kind in ("vector", "random_vector", "other_vector", "feedback_vector"):
        layer, direction = point_direction(point, resolve)
        if kind == "random_vector":
            direction = random_direction(direction, int(point.param("seed", 0)))
        if kind == "other_vector":
            layer, direction = norm_matched(point, direction, resolve)
        if kind == "feedback_vector":  # the strength: a controller that sets alpha from each step's speed
            add, strength = FeedbackVectorAdd, speed_feedback(point, adapter).controller
        else:
            add, strength = VectorAdd, float(point.param("alpha"))
        return add(
            layer,
            torch.as_tensor(direction, dtype=torch.float32),
            strength,
            VECTOR_SITES[point.param("site", "resid")],
            positions,
            phase,
            point.param("expert"),
            denoising_window(point),
        ).apply(adapter)
    if kind == "sae_feature":
        sae = load_sae(resolve(point.param("sae")))
        return SAEFeature(
            int(point.param("layer")),
            sae,
            int(point.param("feature")),
            float(point.param("alpha")),
            positions,
            phase,
            point.param("expert"),
            denoising_window(point),
        ).apply(adapter)
    raise VlaSteerError(f"condition type {kind!r} has no intervention")


#: A vector condition's ``site`` -> the hook site it adds to (``mlp``: the FFN activation, d_ffn wide).
VECTOR_SITES = {"resid": "resid", "attn": "attn", "mlp": "ffn"}


def speed_feedback(point: Any, adapter: Any = None) -> SpeedFeedback:
    """A feedback_vector point's controller settings (its keys of FEEDBACK_KEYS; the rest default);
    ``every: plan`` is the policy's ``n_action_steps`` (1 for a policy that does not plan chunks)."""
    given = {key: point.param(key) for key in FEEDBACK_KEYS if point.param(key) is not None}
    if given.get("every") == "plan":
        given["every"] = getattr(adapter, "n_action_steps", 1)
    return SpeedFeedback(**{key: int(v) if key in ("window", "every") else float(v) for key, v in given.items()})


def denoising_window(point: Any) -> DenoisingWindow | None:
    """The denoising steps and chunk positions a point's ``steps`` / ``chunk`` name (None: everywhere)."""
    steps, chunk = parse_steps(point.param("steps")), point.param("chunk")
    if steps is None and chunk is None:
        return None
    return DenoisingWindow(steps, None if chunk is None else tuple(int(j) for j in chunk))


def point_direction(
    point: Any, resolve: Callable[[str], str], key: str = "vectors", method_key: str = "method"
) -> tuple[int, np.ndarray]:
    """(layer, residual-space direction) of a vector grid point: its vectors file's ``method``
    (default residual) at its ``layer`` (default the file's); ``key`` / ``method_key`` name
    another file and method of the point (an other_vector's ``norm_of``)."""
    vectors = load_vectors(resolve(point.param(key)))
    method = point.param(method_key, "residual")
    if method not in vectors.methods or vectors.methods[method].space != "residual":
        usable = [m for m, v in vectors.methods.items() if v.space == "residual"]
        raise VlaSteerError(
            f"vectors method {method!r} is not a residual-space direction in {point.param(key)}; choose one of {usable}"
        )
    return int(point.param("layer", vectors.layer)), vectors.methods[method].direction


def norm_matched(point: Any, direction: np.ndarray, resolve: Callable[[str], str]) -> tuple[int, np.ndarray]:
    """An other_vector point's (layer, direction): ``direction`` scaled to the norm of its ``norm_of``
    direction, at that direction's layer unless the point names one."""
    layer, target = point_direction(point, resolve, "norm_of", "norm_method")
    norm = float(np.linalg.norm(direction))
    if norm == 0.0:
        raise VlaSteerError(f"condition {point.condition!r}: {point.param('vectors')} holds a zero direction")
    return layer, direction * (float(np.linalg.norm(target)) / norm)


def load_steer_intervention(
    path: Path | str, adapter: VLAAdapter, model_path: str | None = None, allow_mismatch: bool = False
) -> tuple[Callable[[], ContextManager[Any]], dict[str, Any]]:
    """A steering spec file (:func:`steering.experiment.validation.load_steer_spec`) checked against ``adapter``:
    (a factory of its intervention context, the identity a run records: the spec's file, its
    condition and the digests of the files it names). SpecError naming the file and key."""
    condition = load_steer_spec(path)
    if isinstance(condition.get("alpha"), list):
        raise SpecError(
            f"{path} key 'alpha' is {condition['alpha']!r}; expected one number (a list of alphas is a "
            "sweep: give the file to an experiment condition {type: spec, file: ...})"
        )
    check_steer_spec_model(condition, adapter, model_path, allow_mismatch)
    meta = condition.pop("_steer_spec")
    (point,) = expand_condition(condition)
    files = {condition[k]: tree_sha256(Path(condition[k])) for k in STEER_FILE_KEYS if k in condition}
    identity = {"steer_spec": meta["file"], "condition": condition, "files": files}
    if allow_mismatch:
        identity["allow_mismatch"] = True
    return (lambda: condition_intervention(adapter, point, str)), identity


def steered_policy(
    model: str, seed: int = 0, load: Any = None, steer: Path | str | None = None, allow_mismatch: bool = False
) -> tuple[Any, Callable[[], ContextManager[Any]] | None, dict[str, Any] | None]:
    """What `vla-steer evaluate` runs, in its own process and in each worker: the policy ``model``
    loads (``load``: its LoadOptions), and ``steer``'s intervention on it with the identity a run
    records (both None unsteered)."""
    policy = load_policy(model, seed, load)
    if steer is None:
        return policy, None, None
    intervention, identity = load_steer_intervention(steer, policy, model, allow_mismatch)
    return policy, intervention, identity


def steered_policy_setup(*args: Any) -> tuple[Any, Callable[[], ContextManager[Any]] | None]:
    """:func:`steered_policy`'s policy and intervention: a worker's setup (rollouts.runner.Workers)."""
    return steered_policy(*args)[:2]
