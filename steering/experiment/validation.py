"""Experiment specs and steering spec files, checked whole before the first episode.

Two passes, both raising :class:`steering.experiment.spec.SpecError` with one line that names the spec
file, the key (``conditions[2] ('fast') key 'alpha'``) and what was expected:

- :func:`read_spec_file` / :func:`check_raw_spec`: the file is text, is YAML (syntax errors give
  the spec's own path, line and column), and every key has the right type: ``episodes: two`` is
  not a whole number, ``conditions: unsteered`` is not a list, ``alpha`` is a number or a list of
  numbers, a ``sae_feature`` names its ``layer``, and so on. Nothing is loaded.
- :func:`validate_spec`: what the spec points at. The model loads (as the workers will load it;
  with only unsteered conditions its directory need only exist, so a large model loads once);
  every condition that steers the model's internals has a real model (not ``random`` or
  ``expert``); every clusters, vectors and SAE file exists and loads; clusters were made for this
  model's layers x FFN width; vectors and SAEs are as wide as its residual stream; layers, SAE
  features and cluster sizes are in range; positions and phases are known names.

:func:`steering.experiment.run.run_experiment` runs :func:`validate_spec` before it creates the run
directory, so a bad spec leaves nothing behind.

A **steering spec file** (:func:`load_steer_spec`) is one intervention on its own: a YAML mapping
with a condition's keys (``type`` vector / random_vector / sae_feature / neurons / random_neurons,
its direction file, ``layer``, ``positions``, ``phase``, ``alpha``) and, optionally, the
``model`` it was derived on, that model's ``weights_sha256`` and a free-text ``description``.
``vla-steer evaluate --steer FILE`` runs it; an experiment condition ``{type: spec, file: FILE}``
(with ``alpha``, ``layer``, ``positions`` or ``phase`` overriding the file's) is that condition.
Its errors name the spec file and the key (``faster.yaml key 'alpha' is 'x'; expected ...``).
"""

from __future__ import annotations

import itertools
import math
import warnings
from pathlib import Path
from typing import Any, Callable, Mapping

from interp.adapters.loader import load_policy
from interp.hooks import NAMED_POSITIONS, PHASES
from interp.interventions import parse_steps
from interp.token_space import load_cluster
from rollouts import tasks as T
from rollouts.libero import parse_env_name
from rollouts.metrics import matched_random_controls
from rollouts.multiple_tests import BASELINE_KINDS, CORRECTIONS, FAMILY_METRICS
from rollouts.runner import model_identity
from sae.io import load_sae, sae_site
from steering.experiment.spec import (
    CONDITION_KEYS,
    RENAMED_KEYS,
    SPEC_KEYS,
    ExperimentSpec,
    SpecError,
    resolve_matched_controls,
)
from steering.vectors import load_vectors
from vla_steer.errors import VlaSteerError, refuse_mismatch
from vla_steer.files import parse_yaml, read_text_file

#: Keys a condition of each type must give (the rest have defaults; a random_neurons condition with
#: ``matched_to`` takes its clusters and alpha from the neurons condition it names).
REQUIRED_KEYS: dict[str, tuple[str, ...]] = {
    "unsteered": (),
    "neurons": ("clusters", "alpha"),
    "random_neurons": ("clusters", "alpha"),
    "vector": ("vectors", "alpha"),
    "sae_feature": ("sae", "feature", "alpha", "layer"),
    "random_vector": ("vectors", "alpha"),
    "other_vector": ("vectors", "norm_of", "alpha"),
    "feedback_vector": ("vectors", "reference", "target_ratio", "alpha_max"),
    "spec": ("file",),
}
#: Condition types that steer the model's internals (they need a model directory).
STEERED_TYPES = (
    "neurons",
    "random_neurons",
    "vector",
    "sae_feature",
    "random_vector",
    "other_vector",
    "feedback_vector",
)
#: Control types whose ``matched_to`` supplies the required keys, and what they still need themselves.
MATCHED_CONTROL_TYPES = {"random_neurons": (), "random_vector": (), "other_vector": ("vectors",)}
#: Keys of a steering spec file besides its condition's: what it belongs to, and a note.
STEER_META_KEYS = {"model", "weights_sha256", "description"}
#: Condition types a steering spec file may hold (a control's matched_to needs an experiment).
STEER_TYPES = ("vector", "random_vector", "sae_feature", "neurons", "random_neurons", "feedback_vector")
_FILE_KINDS = {
    "clusters": "a clusters YAML (`vla-steer clusters`)",
    "vectors": "a vectors .safetensors file (`vla-steer vectors`)",
    "sae": "a SAELens SAE directory (`vla-steer sae finetune`)",
}
_SOURCE_ATTR = "_spec_source"
_STEER_SPECS_ATTR = "_steer_specs"


# ----- the file ----------------------------------------------------------------------------------
def read_spec_file(path: Path | str, what: str = "experiment spec") -> Any:
    """The YAML document in ``path``; SpecError when it is missing, binary or not YAML (a key given
    twice in one mapping included)."""
    path = Path(path)
    text = read_text_file(path, SpecError, f"expected an {what} (a YAML file)", missing=f"{what} not found: {path}")
    return parse_yaml(text, path, SpecError)


# ----- types, before anything is loaded ----------------------------------------------------------
def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    """A finite int or float (YAML's ``.nan`` and ``.inf`` are floats, and are refused)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _label(index: int, condition: Mapping[str, Any]) -> str:
    return f"conditions[{index}] ({str(condition.get('name', condition.get('type', '?')))!r})"


def check_raw_spec(raw: Any, source: Path | str = "<spec>") -> None:
    """Every key of a spec (as read from YAML) has the right type; SpecError naming the first that
    does not. Files are not opened here (see :func:`validate_spec`)."""
    if not isinstance(raw, Mapping):
        got = "an empty file" if raw is None else f"a {type(raw).__name__} ({_shown(raw)})"
        raise SpecError(f"{source}: expected a mapping with keys {', '.join(sorted(SPEC_KEYS))}; got {got}")
    unknown = sorted(set(raw) - SPEC_KEYS, key=str)
    if unknown:
        raise SpecError(
            f"{source}: unknown key(s) {', '.join(map(repr, unknown))}; valid keys: {', '.join(sorted(SPEC_KEYS))}"
        )
    for key in ("model", "tasks", "conditions"):
        if key not in raw:
            raise SpecError(f"{source}: missing key {key!r}")

    def bad(key: str, expected: str) -> SpecError:
        return SpecError(f"{source}: key {key!r} is {_shown(raw[key])}; expected {expected}")

    if not isinstance(raw["model"], str) or not raw["model"].strip():
        raise bad("model", "a model directory, 'random' or 'expert'")
    if "env" in raw and (not isinstance(raw["env"], str) or not raw["env"]):
        raise bad("env", "'tabletop' or 'libero:<suite>[:<task>]'")
    tasks = raw["tasks"]
    if isinstance(tasks, str):
        tasks = [tasks]
    if not isinstance(tasks, list) or not tasks or not all(isinstance(t, str) and t for t in tasks):
        raise bad("tasks", "a task name or a non-empty list of task names (see `vla-steer tasks`)")
    if "styles" in raw:
        styles = raw["styles"]
        if not isinstance(styles, list) or not styles or not all(s is None or isinstance(s, str) for s in styles):
            raise bad("styles", "a non-empty list of styles, e.g. ['', 'quickly'] ('' is the default style)")
    for key, low in (("episodes", 1), ("max_steps", 1), ("gifs", 0), ("seed", 0), ("image_size", 16)):
        if key not in raw or (key == "image_size" and raw[key] is None):
            continue
        if not _is_int(raw[key]) or (low is not None and raw[key] < low):
            raise bad(key, "a whole number" + (f" >= {low}" if low is not None else ""))
    if "name" in raw and (not isinstance(raw["name"], str) or not raw["name"]):
        raise bad("name", "a non-empty string")
    if "base_dir" in raw and (not isinstance(raw["base_dir"], str) or not raw["base_dir"]):
        raise bad("base_dir", "the folder the spec's relative paths resolve against")
    if raw.get("family") is not None:  # a run's spec.json records null: the default family
        _check_family(raw["family"], source)
    conditions = raw["conditions"]
    if not isinstance(conditions, list) or not conditions:
        raise bad("conditions", "a non-empty list of condition mappings, e.g. [{name: unsteered, type: unsteered}]")
    for i, condition in enumerate(conditions):
        check_raw_condition(condition, i, source)
    if raw.get("env", "tabletop") == "tabletop":
        for task, style in itertools.product(tasks, raw.get("styles") or [""]):
            try:
                T.parse_style(style, task)
            except VlaSteerError as err:
                key = "tasks" if task not in T.TASKS else "styles"
                raise SpecError(f"{source}: key {key!r}: {err}") from None


FAMILY_KEYS = {"metrics", "baselines", "correction", "alpha"}


def _check_family(family: Any, source: Path | str) -> None:
    """The spec's ``family``: which comparisons' measures are corrected together, and how."""
    where = f"{source}: key 'family'"
    if not isinstance(family, Mapping):
        raise SpecError(f"{where} is {_shown(family)}; expected a mapping with keys {', '.join(sorted(FAMILY_KEYS))}")
    unknown = sorted(set(family) - FAMILY_KEYS, key=str)
    if unknown:
        raise SpecError(
            f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; valid: {', '.join(sorted(FAMILY_KEYS))}"
        )
    for key, allowed in (("metrics", FAMILY_METRICS), ("baselines", BASELINE_KINDS)):
        value = family.get(key, [allowed[0]])
        if not isinstance(value, list) or not value or any(v not in allowed for v in value):
            raise SpecError(f"{where}.{key} is {_shown(value)}; expected a non-empty list of {', '.join(allowed)}")
    if family.get("correction", "holm") not in CORRECTIONS:
        raise SpecError(
            f"{where}.correction is {_shown(family['correction'])}; expected one of {', '.join(CORRECTIONS)}"
        )
    alpha = family.get("alpha", 0.05)
    if not _is_number(alpha) or not 0 < alpha < 1:
        raise SpecError(f"{where}.alpha is {_shown(alpha)}; expected a level between 0 and 1, e.g. 0.05")


def check_raw_condition(condition: Any, index: int, source: Path | str = "<spec>") -> None:
    """One entry of ``conditions``: a mapping with a known type, its keys and their types."""
    types = ", ".join(CONDITION_KEYS)
    if not isinstance(condition, Mapping):
        raise SpecError(
            f"{source}: conditions[{index}] is {_shown(condition)}; expected a mapping with a 'type' (one of {types})"
        )
    _check_condition_fields(condition, f"{source}: {_label(index, condition)}", CONDITION_KEYS)


def _check_condition_fields(
    condition: Mapping[str, Any], where: str, valid: Mapping[str, set[str]], extra: set[str] = frozenset()
) -> None:
    """A condition mapping's type, keys and their types; SpecError messages start with ``where``.
    ``valid``: the types allowed there and their keys; ``extra``: other keys allowed beside them."""
    types = ", ".join(valid)
    kind = condition.get("type")
    if kind is None:
        raise SpecError(f"{where}: missing key 'type'; expected one of {types}")
    if not isinstance(kind, str) or kind not in valid:
        raise SpecError(f"{where}: unknown type {_shown(kind)}; valid types: {types}")
    renames = RENAMED_KEYS.get(kind, {})  # old names still read
    unknown = sorted(set(condition) - valid[kind] - set(renames) - set(extra), key=str)
    if unknown:
        raise SpecError(
            f"{where}: unknown key(s) {', '.join(map(repr, unknown))} for type {kind!r}; "
            f"valid keys: {', '.join(sorted(valid[kind] | set(extra)))}"
        )
    condition = {renames.get(k, k): v for k, v in condition.items()}
    required = REQUIRED_KEYS[kind]
    if kind in MATCHED_CONTROL_TYPES and "matched_to" in condition:
        required = MATCHED_CONTROL_TYPES[kind]
    missing = [key for key in required if key not in condition]
    if missing:
        raise SpecError(
            f"{where}: missing key(s) {', '.join(map(repr, missing))}; a {kind} condition needs {', '.join(required)}"
        )

    def bad(key: str, expected: str) -> SpecError:
        return SpecError(f"{where} key {key!r} is {_shown(condition[key])}; expected {expected}")

    def axis_ok(value: Any, test) -> bool:
        values = value if isinstance(value, list) else [value]
        return bool(values) and all(test(v) for v in values)

    checks = {
        "name": (lambda v: isinstance(v, str) and v != "", "a non-empty string"),
        "clusters": (lambda v: isinstance(v, str) and v != "", _FILE_KINDS["clusters"]),
        "vectors": (lambda v: isinstance(v, str) and v != "", _FILE_KINDS["vectors"]),
        "norm_of": (lambda v: isinstance(v, str) and v != "", _FILE_KINDS["vectors"]),
        "norm_method": (lambda v: isinstance(v, str) and v != "", "a method name in the norm_of file"),
        "sae": (lambda v: isinstance(v, str) and v != "", _FILE_KINDS["sae"]),
        "alpha": (lambda v: axis_ok(v, _is_number), "a finite number or a non-empty list of finite numbers"),
        "sizes": (
            lambda v: axis_ok(v, lambda s: _is_int(s) and s >= 1),
            "a whole number >= 1 or a non-empty list of them",
        ),
        "layer": (lambda v: _is_int(v) and v >= 0, "a block index (a whole number >= 0)"),
        "feature": (lambda v: _is_int(v) and v >= 0, "an SAE feature index (a whole number >= 0)"),
        "seed": (lambda v: _is_int(v) and v >= 0, "a whole number >= 0"),
        "matched_to": (
            lambda v: isinstance(v, str) and v != "",
            "the name of a neurons (random_neurons) or vector (random_vector, other_vector) condition",
        ),
        "file": (lambda v: isinstance(v, str) and v != "", "a steering spec file (YAML)"),
        "model": (lambda v: isinstance(v, str) and v != "", "the model directory or shipped name it was derived on"),
        "weights_sha256": (lambda v: isinstance(v, str) and len(v) == 64, "the model's weights digest (64 hex)"),
        "description": (lambda v: isinstance(v, str), "a string"),
        "method": (lambda v: isinstance(v, str) and v != "", "a method name in the vectors file, e.g. 'residual'"),
        "positions": (
            lambda v: (
                (isinstance(v, str) and v != "")
                or (isinstance(v, list) and bool(v) and all(_is_int(p) and p >= 0 for p in v))
            ),
            "a positions name (all, last, instruction, image, state, action) or a list of absolute positions",
        ),
        "phase": (lambda v: isinstance(v, str), "'every_step' or 'prefill'"),
        "expert": (lambda v: isinstance(v, str) and v != "", "a layer group of the model, e.g. 'action' (pi0.5)"),
        "site": (lambda v: v in VECTOR_SITES, f"one of {', '.join(VECTOR_SITES)}"),
        "steps": (_steps_ok, "'all', 'first:K' (the first K denoising steps) or a list of steps (whole numbers >= 1)"),
        "chunk": (
            lambda v: isinstance(v, list) and bool(v) and all(_is_int(j) and j >= 0 for j in v),
            "a list of chunk positions (whole numbers >= 0)",
        ),
        **FEEDBACK_CHECKS,
    }
    for key, (test, expected) in checks.items():
        if key in condition and not test(condition[key]):
            raise bad(key, expected)
    if kind == "feedback_vector" and abs(condition.get("alpha_init", 0.0)) > condition["alpha_max"]:
        raise bad("alpha_init", f"a number within +-alpha_max ({condition['alpha_max']})")


#: The keys of a feedback_vector's controller (steering.feedback) and what each must hold.
FEEDBACK_CHECKS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "reference": (
        lambda v: _is_number(v) and v > 0,
        "the unsteered displacement per step in metres, > 0 (displacement_per_step of an unsteered run)",
    ),
    "target_ratio": (
        lambda v: _is_number(v) and v > 0,
        "the target speed as a ratio of 'reference', > 0 (1.4: 40 % faster)",
    ),
    "alpha_max": (lambda v: _is_number(v) and v >= 0, "the largest |alpha| the controller may set, a number >= 0"),
    "kp": (lambda v: _is_number(v) and v >= 0, "a proportional gain >= 0 (0 with ki 0: a fixed alpha_init)"),
    "ki": (lambda v: _is_number(v) and v >= 0, "an integral gain >= 0 (0: none)"),
    "kd": (lambda v: _is_number(v) and v >= 0, "a derivative gain >= 0 (0: none)"),
    "window": (lambda v: _is_int(v) and v >= 1, "the steps the speed is averaged over, a whole number >= 1"),
    "alpha_init": (_is_number, "the alpha before the window fills, a finite number"),
    "every": (
        lambda v: v == "plan" or (_is_int(v) and v >= 1),
        "the steps between the controller's updates, a whole number >= 1, or 'plan' (the policy's n_action_steps)",
    ),
    "gate": (
        lambda v: _is_number(v) and v >= 0,
        "the speed, as a ratio of 'reference', below which the alpha is 0, a number >= 0 (0: never)",
    ),
}


def _steps_ok(value: Any) -> bool:
    try:
        parse_steps(value)
    except VlaSteerError:
        return False
    return True


# ----- what the spec points at -------------------------------------------------------------------
def spec_source(spec: ExperimentSpec) -> str:
    """The file a spec was read from (as parse_spec was told), for messages."""
    return str(getattr(spec, _SOURCE_ATTR, None) or Path(spec.base_dir) / "<spec>")


def set_spec_source(spec: ExperimentSpec, source: Path | str) -> ExperimentSpec:
    """Remember the spec's file on the object (not a dataclass field: spec.json stays as it was)."""
    setattr(spec, _SOURCE_ATTR, str(source))
    return spec


def validate_spec(spec: ExperimentSpec, load: Any = None, allow_mismatch: bool = False) -> None:
    """Load what the spec names and check it against the model (``load``: its LoadOptions);
    SpecError naming the spec file, the key and what was expected. Run before any file of the run
    is written. An artifact made elsewhere (an SAE trained at another layer, a steering spec
    derived on another model) is refused unless ``allow_mismatch``."""
    source = spec_source(spec)
    conditions = resolve_matched_controls(spec.conditions)
    steered = [(i, c) for i, c in enumerate(conditions) if c.get("type") in STEERED_TYPES]
    _check_env(spec, source)
    if spec.model in ("random", "expert"):
        if steered:
            i, condition = steered[0]
            raise SpecError(
                f"{source}: {_label(i, condition)} is a {condition['type']} condition: it steers the "
                f"model's internals, but key 'model' is {spec.model!r}; expected a model directory"
            )
        return
    if not steered:  # nothing to check against the model: leave loading it to the workers
        path = Path(spec.resolve(spec.model))
        if not path.is_dir():
            raise SpecError(
                f"{source}: key 'model' is {spec.model!r}: no model directory at {path}; expected a "
                "model directory, a shipped checkpoint's name (`vla-steer models`), 'random' or 'expert'"
            )
        return
    adapter = _load_model(spec, source, load)
    for i, condition in steered:
        where = f"{source}: {_label(i, condition)}"
        check_condition_against(adapter, condition, where, spec.resolve, f"model {spec.model!r}", allow_mismatch)
        meta = getattr(spec, _STEER_SPECS_ATTR, {}).get(i)
        if meta is not None:
            check_recorded_model(meta, f"{where} key 'file': {meta['file']}", spec.resolve(spec.model), allow_mismatch)


def _check_env(spec: ExperimentSpec, source: str) -> None:
    if spec.env == "tabletop":
        return
    import importlib.util

    for task in spec.tasks:
        try:
            parse_env_name(spec.env, task)
        except VlaSteerError as err:
            raise SpecError(f"{source}: key 'env': {err}") from None
    if importlib.util.find_spec("libero") is None:
        raise SpecError(
            f"{source}: key 'env' is {spec.env!r}: LIBERO scenes need the optional extra "
            "(pip install 'vla-steer[libero]'); expected 'tabletop' without it"
        )
    if spec.model == "expert":
        raise SpecError(
            f"{source}: key 'model' is 'expert': the scripted expert acts only in the tabletop "
            f"scene, but key 'env' is {spec.env!r}"
        )


def _load_model(spec: ExperimentSpec, source: str, load: Any = None):
    path = spec.resolve(spec.model)
    try:
        return load_policy(path, spec.seed, load)
    except VlaSteerError as err:
        raise SpecError(f"{source}: key 'model': {err}") from None
    except (OSError, ValueError, KeyError) as err:
        raise SpecError(
            f"{source}: key 'model': cannot load {path} ({type(err).__name__}: {err}); "
            "expected a model directory, 'random' or 'expert'"
        ) from None


def _check_expert(adapter: Any, condition: Mapping[str, Any], where: str, model: str) -> Any:
    """The layer group a condition's ``expert`` names (the model's first without one), and its
    ``steps`` / ``chunk`` only where that group denoises a chunk; SpecError starting with ``where``."""
    groups = list(adapter.layer_groups)
    expert = condition.get("expert", groups[0])
    if expert not in groups:
        raise SpecError(f"{where} key 'expert' is {expert!r}; expected one of {', '.join(groups)} ({model})")
    windowed = [key for key in ("steps", "chunk") if key in condition]
    if windowed:
        steps, size = getattr(adapter, "denoise_steps", None), getattr(adapter, "chunk_size", None)
        if expert == groups[0] or steps is None:
            raise SpecError(
                f"{where} key {windowed[0]!r}: denoising steps and chunk positions exist only in an action "
                f"expert that denoises a chunk; expected 'expert' to name it ({', '.join(groups[1:]) or 'none'} "
                f"in {model})"
            )
        try:
            parse_steps(condition.get("steps"), steps)
        except VlaSteerError as err:
            raise SpecError(f"{where} key 'steps': {err} ({model} denoises in {steps} steps)") from None
        bad = [j for j in condition.get("chunk", []) if size is not None and j >= size]
        if bad:
            raise SpecError(f"{where} key 'chunk' has {bad[0]}; expected chunk positions 0..{size - 1} ({model})")
    return adapter.group(expert)


def check_condition_against(
    adapter: Any,
    condition: Mapping[str, Any],
    where: str,
    resolve: Callable[[str], str],
    model: str,
    allow_mismatch: bool = False,
) -> None:
    """What a steering condition names (files, layers, widths, features, positions, phase) fits the
    loaded model ``adapter`` (called ``model`` in messages); SpecError starting with ``where``. An
    SAE whose cfg.json records another ``hook_layer`` than the condition's ``layer`` (or other
    ``positions`` than the ones the condition names) is refused unless ``allow_mismatch``."""
    positions, phase = condition.get("positions", "all"), condition.get("phase", "every_step")
    if isinstance(positions, str) and positions not in NAMED_POSITIONS:
        raise SpecError(
            f"{where} key 'positions' is {positions!r}; expected one of {', '.join(NAMED_POSITIONS)} "
            "or a list of absolute positions"
        )
    if phase not in PHASES:
        raise SpecError(f"{where} key 'phase' is {phase!r}; expected one of {', '.join(PHASES)}")
    group = _check_expert(adapter, condition, where, model)
    n_layers, d_model = int(group.n_layers), int(group.d_model)
    if condition.get("site") == "mlp":
        d_model = int(group.d_ffn)
    kind = condition["type"]

    def check_layer(layer: int, origin: str) -> None:
        if not 0 <= layer < n_layers:
            raise SpecError(
                f"{where} {origin} is {layer}; expected a block index 0..{n_layers - 1} ({model} has {n_layers} layers)"
            )

    def loaded(key: str, load):
        path = resolve(condition[key])
        try:
            return path, load(path)
        except VlaSteerError as err:
            raise SpecError(f"{where} key {key!r}: {' '.join(str(err).split())}") from None

    if kind in ("neurons", "random_neurons"):
        path, cluster = loaded("clusters", lambda p: load_cluster(p, adapter))
        if not cluster.neurons:
            raise SpecError(f"{where} key 'clusters': {path} holds no neurons; expected a non-empty cluster")
        sizes = condition.get("sizes")
        for size in sizes if isinstance(sizes, list) else [] if sizes is None else [sizes]:
            if size > cluster.size:
                raise SpecError(
                    f"{where} key 'sizes' has {size}; expected at most the {cluster.size} neurons of {path}"
                )
    elif kind in ("vector", "random_vector", "other_vector", "feedback_vector"):

        def direction_file(key: str, method_key: str) -> tuple[str, Any]:
            path, vectors = loaded(key, load_vectors)
            method = condition.get(method_key, "residual")
            usable = [m for m, v in vectors.methods.items() if v.space == "residual"]
            if method not in usable:
                raise SpecError(
                    f"{where} key {method_key!r} is {method!r}; expected a residual-space method of {path}: "
                    f"{', '.join(usable) or '(none)'}"
                )
            width = len(vectors.methods[method].direction)
            if width != d_model:
                raise SpecError(
                    f"{where} key {key!r}: {path} method {method!r} is {width} wide; expected {d_model}, "
                    f"the residual width of {model} (were the vectors computed on another model?)"
                )
            return path, vectors

        path, vectors = direction_file("vectors", "method")
        if kind == "other_vector":  # its layer defaults to the direction whose norm it takes
            path, vectors = direction_file("norm_of", "norm_method")
        layer = condition.get("layer", vectors.layer)
        check_layer(int(layer), "key 'layer'" if "layer" in condition else f"the layer of {path}")
    elif kind == "sae_feature":
        path, sae = loaded("sae", load_sae)
        if sae.d_in != d_model:
            raise SpecError(
                f"{where} key 'sae': {path} has d_in {sae.d_in}; expected {d_model}, the residual "
                f"width of {model} (was the SAE trained on another model?)"
            )
        if condition["feature"] >= sae.d_sae:
            raise SpecError(
                f"{where} key 'feature' is {condition['feature']}; expected 0..{sae.d_sae - 1} "
                f"({path} has {sae.d_sae} features)"
            )
        check_layer(condition["layer"], "key 'layer'")
        site = sae_site(path)
        trained, sites = site["hook_layer"], site["positions"]
        if isinstance(sites, str) and "positions" in condition and condition["positions"] != sites:
            refuse_mismatch(
                f"{where} key 'sae': {path}",
                f"positions {sites!r} (the tokens it was trained on)",
                f"key 'positions' is {condition['positions']!r}",
                allow_mismatch,
                SpecError,
            )
        if trained is not None and trained != condition["layer"]:
            refuse_mismatch(
                f"{where} key 'sae': {path}",
                f"hook_layer {trained} (the layer it was trained at)",
                f"key 'layer' is {condition['layer']}",
                allow_mismatch,
                SpecError,
            )
        hook = group.residual_hook(condition["layer"])
        if trained == condition["layer"] and site["hook_name"] not in (None, hook):
            refuse_mismatch(
                f"{where} key 'sae': {path}",
                f"hook_name {site['hook_name']!r} (the module it was trained on)",
                f"the condition's site is {hook!r} (key 'expert': {condition.get('expert', group.name)!r})",
                allow_mismatch,
                SpecError,
            )


# ----- steering spec files -----------------------------------------------------------------------
def check_steer_spec(raw: Any, source: Path | str) -> None:
    """A steering spec file's mapping (as read from YAML): one condition's keys (no ``name`` is
    needed) plus :data:`STEER_META_KEYS`; SpecError naming the file and the key."""
    valid = {kind: CONDITION_KEYS[kind] - {"matched_to"} for kind in STEER_TYPES}
    if not isinstance(raw, Mapping):
        got = "an empty file" if raw is None else f"a {type(raw).__name__} ({_shown(raw)})"
        raise SpecError(
            f"{source}: expected a steering spec, a mapping with keys type, alpha, layer, positions, "
            f"phase and a direction file; got {got}"
        )
    _check_condition_fields(raw, str(source), valid, STEER_META_KEYS)


#: Keys of a steering spec file that name files (resolved against the spec file's folder).
STEER_FILE_KEYS = ("vectors", "clusters", "sae")


def load_steer_spec(path: Path | str) -> dict[str, Any]:
    """The condition a steering spec file stands for: its keys, with the files it names made
    absolute (relative paths resolve against the file's folder) and its meta keys under
    ``_steer_spec`` (the file, model, digest); SpecError naming the file and the key."""
    path = Path(path)
    raw = read_spec_file(path, "steering spec")
    check_steer_spec(raw, path)
    condition = {k: v for k, v in raw.items() if k not in STEER_META_KEYS}
    for key in STEER_FILE_KEYS:
        if key in condition and not Path(condition[key]).is_absolute():
            condition[key] = str((path.parent / condition[key]).resolve())
    condition.setdefault("name", path.stem)
    condition["_steer_spec"] = {"file": str(path.resolve()), **{k: raw[k] for k in STEER_META_KEYS if k in raw}}
    return condition


#: Keys an experiment's ``{type: spec, file: ...}`` condition may set over its file's.
SPEC_OVERRIDES = ("alpha", "layer", "positions", "phase", "steps", "chunk", "reference", "target_ratio")
#: A vector condition's ``site`` names (steering.experiment.conditions.VECTOR_SITES maps them to hooks).
VECTOR_SITES = ("resid", "attn", "mlp")


def inline_spec_condition(
    condition: Mapping[str, Any], index: int, source: Path | str, base_dir: Path | str, metas: dict | None = None
) -> dict[str, Any]:
    """An experiment condition ``{type: spec, file: F, ...}`` as the condition ``F`` holds (its name
    the condition's, else F's stem; ``alpha``, ``layer``, ``positions``, ``phase`` overriding F's).
    ``metas``, if given, gets F's recorded identity (file, model, digest) under ``index``."""
    file = Path(condition["file"])
    file = file if file.is_absolute() else Path(base_dir) / file
    try:
        inner = load_steer_spec(file)
    except SpecError as err:
        raise SpecError(f"{source}: {_label(index, condition)} key 'file': {err}") from None
    meta = inner.pop("_steer_spec")
    if metas is not None:
        metas[index] = meta
    overrides = {k: condition[k] for k in SPEC_OVERRIDES if k in condition}
    return {**inner, **overrides, "name": condition.get("name", inner["name"])}


def check_steer_spec_model(
    condition: Mapping[str, Any], adapter: Any, model_path: str | None = None, allow_mismatch: bool = False
) -> None:
    """A loaded steering spec (:func:`load_steer_spec`) fits ``adapter``: its files, layer, widths and
    positions (SpecError naming the file and key), and the model it records
    (:func:`check_recorded_model`)."""
    meta = condition.get("_steer_spec", {})
    source = meta.get("file", "<steering spec>")
    check_condition_against(adapter, condition, source, lambda p: p, f"model {model_path or adapter!r}", allow_mismatch)
    if model_path is not None:
        check_recorded_model(meta, source, model_path, allow_mismatch)


def check_recorded_model(meta: Mapping[str, Any], where: str, model_path: str, allow_mismatch: bool = False) -> None:
    """A steering spec's recorded ``weights_sha256`` (the model it was derived on) is ``model_path``'s;
    else refused (SpecError starting with ``where``) unless ``allow_mismatch``. The same rule for
    ``evaluate --steer`` and an experiment's ``{type: spec}`` conditions."""
    wanted = meta.get("weights_sha256")
    if not wanted or not Path(model_path).is_dir():
        return
    have = model_identity(model_path)["weights_sha256"]
    if have != wanted:
        refuse_mismatch(
            where,
            f"model {meta.get('model', '(unnamed)')!r} (weights_sha256 {wanted[:12]}...)",
            f"the model used is {model_path} (weights_sha256 {str(have)[:12]}...)",
            allow_mismatch,
            SpecError,
        )


# ----- reading a spec file into an ExperimentSpec ------------------------------------------------
def load_spec(path: Path | str) -> ExperimentSpec:
    """Read and type-check a YAML spec (steering.experiment.validation); files it names are checked by validate_spec."""
    return parse_spec(read_spec_file(path), Path(path))


def parse_spec(raw: Any, source: Path | str = "<spec>") -> ExperimentSpec:
    check_raw_spec(raw, source)  # every key's type, one line naming the file and key
    tasks = [raw["tasks"]] if isinstance(raw["tasks"], str) else list(raw["tasks"])
    styles = [s or "" for s in raw.get("styles", [""])]
    if raw.get("env", "tabletop") == "tabletop":
        for task, style in itertools.product(tasks, styles):
            T.parse_style(style, task)
    base_dir = _base_dir(raw, source)
    metas: dict[int, dict[str, Any]] = {}
    conditions = _inline_spec_files(_renamed_keys(raw["conditions"], source), source, base_dir, metas)
    spec = ExperimentSpec(
        model=str(raw["model"]),
        tasks=tasks,
        conditions=conditions,
        env=raw.get("env", "tabletop"),
        styles=styles,
        episodes=int(raw.get("episodes", 10)),
        seed=int(raw.get("seed", 0)),
        max_steps=int(raw.get("max_steps", 400)),
        gifs=int(raw.get("gifs", 2)),
        image_size=raw.get("image_size"),
        name=raw.get("name", Path(str(source)).stem),
        family=dict(raw["family"]) if raw.get("family") is not None else None,
        base_dir=base_dir,
    )
    setattr(spec, _STEER_SPECS_ATTR, metas)
    names = [point.id for point in spec.grid()]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise SpecError(f"{source}: condition points must be unique, repeated: {', '.join(duplicates)}")
    _check_matched_controls(spec, source)
    return set_spec_source(spec, source)


def _base_dir(raw: Any, source: Path | str) -> str:
    """Where the spec's relative paths resolve: its own folder, or ``base_dir`` when it names one
    (a run's spec.json records the folder of the spec it was run from, so it can be run again)."""
    folder = Path(str(source)).parent
    if not raw.get("base_dir"):
        return str(folder)
    base = folder / raw["base_dir"]
    if not base.is_dir():
        raise SpecError(
            f"{source}: key 'base_dir' is {raw['base_dir']!r}: no folder at {base}; expected the folder "
            "the spec's relative paths resolve against"
        )
    return str(base)


def _inline_spec_files(conditions: Any, source: Path | str, base: str, metas: dict[int, dict[str, Any]]) -> Any:
    """Every ``{type: spec, file: F}`` condition replaced by the condition F holds (relative F
    against ``base``, the spec's ``base_dir``; errors name the spec, the condition and F's key);
    each F's recorded identity goes into ``metas`` under its condition's index."""
    if not isinstance(conditions, list):
        return conditions
    return [
        inline_spec_condition(c, i, source, base, metas) if isinstance(c, dict) and c.get("type") == "spec" else c
        for i, c in enumerate(conditions)
    ]


def _check_matched_controls(spec: ExperimentSpec, source: Path | str) -> None:
    """Each neurons point may have at most one matched random control (else which one a report row
    is compared to would be a guess)."""
    grid = {point.id: (point.condition, point.type, dict(point.params)) for point in spec.grid()}
    for point, controls in matched_random_controls(grid).items():
        if len(controls) > 1:
            raise SpecError(
                f"{source}: neurons point {point!r} has {len(controls)} matched random controls "
                f"({', '.join(controls)}); keep one, or give each random_neurons condition "
                "'matched_to: <neurons condition>' and a clusters file of its own"
            )


def _renamed_keys(conditions: Any, source: Path | str) -> Any:
    """The conditions with old key names (:data:`RENAMED_KEYS`) renamed, warning once per key."""

    if not isinstance(conditions, list):
        return list(conditions) if isinstance(conditions, tuple) else conditions
    out = []
    for condition in conditions:
        renames = RENAMED_KEYS.get(condition.get("type"), {}) if isinstance(condition, dict) else {}
        for old, new in renames.items():
            if old in condition:
                name = condition.get("name", condition.get("type"))
                if new in condition:
                    raise SpecError(f"{source}: condition {name!r} gives both {old!r} and {new!r}; keep {new!r}")
                warnings.warn(
                    f"{source}: condition {name!r}: key {old!r} is deprecated, use {new!r} (same meaning)",
                    FutureWarning,
                    stacklevel=3,
                )
                condition = {(new if k == old else k): v for k, v in condition.items()}
        out.append(condition)
    return out
