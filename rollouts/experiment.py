"""Steering experiments: conditions x tasks x episodes with paired seeds, in parallel, resumable.

A YAML spec names a model, tasks, episodes and conditions; every condition expands into grid
points (alpha x cluster size ...). Episode i of a task starts from seed `seed + i` under EVERY
point, so any two conditions are compared pair by pair. Workers are processes that each load the
model once; the main process is the only writer of `episodes.jsonl`, which makes resuming safe:
finished (point, task, style, episode) keys are skipped.
"""
from __future__ import annotations

import itertools
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from rollouts import tasks as T
from rollouts.runner import episode_log, read_episodes
from vla_steer.errors import VlaSteerError
from vla_steer.files import run_lock
from vla_steer.interrupts import raise_if_interrupted

SPEC_KEYS = {"model", "env", "tasks", "styles", "episodes", "seed", "max_steps", "conditions", "gifs",
             "image_size", "name", "base_dir"}
CONDITION_KEYS = {
    "unsteered": {"name", "type"},
    "neurons": {"name", "type", "clusters", "alpha", "sizes", "positions", "phase"},
    "random_neurons": {"name", "type", "clusters", "alpha", "sizes", "positions", "phase", "seed", "matched_to"},
    "vector": {"name", "type", "vectors", "method", "alpha", "layer", "positions", "phase"},
    "sae_feature": {"name", "type", "sae", "feature", "alpha", "layer", "positions", "phase"},
    # a direction of the named vectors' norm, drawn at random (seeded): the same-site control
    "random_vector": {"name", "type", "vectors", "method", "alpha", "layer", "positions", "phase", "seed",
                      "matched_to"},
    # a steering spec file (rollouts.spec.load_steer_spec), read into the condition it holds
    "spec": {"name", "type", "file", "alpha", "layer", "positions", "phase"},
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
        if not self.params:
            return self.condition
        return self.condition + "@" + ",".join(f"{k}={v}" for k, v in self.params if k in _GRID_KEYS)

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
    base_dir: str = "."             # relative paths in the spec resolve against the spec's folder

    def grid(self) -> list[GridPoint]:
        return [point for condition in resolve_matched_controls(self.conditions)
                for point in expand_condition(condition)]

    def resolve(self, path: str) -> str:
        """A path of the spec: absolute as is; relative against the spec's folder; a shipped
        checkpoint's name (``tiny-vla-default``, ``base-lm``) when no such file is there."""
        from interp.models import SHIPPED_CHECKPOINTS, checkpoint_path

        p = Path(path)
        if p.is_absolute() or path in ("random", "expert"):
            return str(p)
        local = Path(self.base_dir) / p
        if not local.exists() and path in SHIPPED_CHECKPOINTS:
            return str(checkpoint_path(path))
        return str(local)


def load_spec(path: Path | str) -> ExperimentSpec:
    """Read and type-check a YAML spec (rollouts.spec); files it names are checked by validate_spec."""
    from rollouts.spec import read_spec_file

    return parse_spec(read_spec_file(path), Path(path))


def parse_spec(raw: Any, source: Path | str = "<spec>") -> ExperimentSpec:
    from rollouts.spec import check_raw_spec

    check_raw_spec(raw, source)        # every key's type, one line naming the file and key
    tasks = [raw["tasks"]] if isinstance(raw["tasks"], str) else list(raw["tasks"])
    styles = [s or "" for s in raw.get("styles", [""])]
    if raw.get("env", "tabletop") == "tabletop":
        for task, style in itertools.product(tasks, styles):
            T.parse_style(style, task)
    conditions = _inline_spec_files(_renamed_keys(raw["conditions"], source), source)
    spec = ExperimentSpec(model=str(raw["model"]), tasks=tasks, conditions=conditions,
                          env=raw.get("env", "tabletop"), styles=styles,
                          episodes=int(raw.get("episodes", 10)), seed=int(raw.get("seed", 0)),
                          max_steps=int(raw.get("max_steps", 400)), gifs=int(raw.get("gifs", 2)),
                          image_size=raw.get("image_size"), name=raw.get("name", Path(str(source)).stem),
                          base_dir=_base_dir(raw, source))
    names = [point.id for point in spec.grid()]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise SpecError(f"{source}: condition points must be unique, repeated: {', '.join(duplicates)}")
    _check_matched_controls(spec, source)
    from rollouts.spec import set_spec_source

    return set_spec_source(spec, source)


def _base_dir(raw: Any, source: Path | str) -> str:
    """Where the spec's relative paths resolve: its own folder, or ``base_dir`` when it names one
    (a run's spec.json records the folder of the spec it was run from, so it can be run again)."""
    folder = Path(str(source)).parent
    return str(folder / raw["base_dir"]) if raw.get("base_dir") else str(folder)


def _inline_spec_files(conditions: Any, source: Path | str) -> Any:
    """Every ``{type: spec, file: F}`` condition replaced by the condition F holds (relative F
    against the spec's folder; errors name the spec, the condition and F's key)."""
    from rollouts.spec import inline_spec_condition

    if not isinstance(conditions, list):
        return conditions
    base = Path(str(source)).parent
    return [inline_spec_condition(c, i, source, base) if isinstance(c, dict) and c.get("type") == "spec" else c
            for i, c in enumerate(conditions)]


# ----- matched random controls (rollouts.metrics.matched_random_controls pairs neuron ones) ---------
#: What a `random_neurons` condition with `matched_to: X` takes from neurons condition X.
MATCHED_KEYS = ("clusters", "alpha", "sizes", "positions", "phase")
#: Per control type: the type it is matched to and the keys it takes from that condition.
MATCHED_CONTROLS = {"random_neurons": ("neurons", MATCHED_KEYS),
                    "random_vector": ("vector", ("vectors", "method", "alpha", "layer", "positions", "phase"))}


def resolve_matched_controls(conditions: list) -> list:
    """Conditions with every ``random_neurons`` + ``matched_to: X`` given X's clusters file,
    alpha, sizes, positions and phase: one random set per point of X, with X's per-layer counts
    (its own ``seed``); and every ``random_vector`` + ``matched_to: X`` given vector condition X's
    vectors file, method, alpha, layer, positions and phase (a random direction of X's norm at X's
    site). The spec as written is kept; this is what its grid expands."""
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
                raise SpecError(f"condition {name!r}: matched_to {target!r} must name a {target_type} condition; "
                                f"the spec's {target_type} conditions: {', '.join(candidates) or 'none'}")
            if len(found) > 1:
                raise SpecError(f"condition {name!r}: matched_to {target!r} is ambiguous: {len(found)} conditions "
                                "have that name")
            given = [k for k in keys if k in condition]
            if given:
                raise SpecError(f"condition {name!r}: matched_to {target!r} takes {', '.join(keys)} from "
                                f"{target!r}; remove {', '.join(map(repr, given))}")
            condition = {**condition, **{k: found[0][k] for k in keys if k in found[0]}}
        out.append(condition)
    return out


def _check_matched_controls(spec: ExperimentSpec, source: Path | str) -> None:
    """Each neurons point may have at most one matched random control (else which one a report row
    is compared to would be a guess)."""
    from rollouts.metrics import matched_random_controls

    grid = {point.id: (point.condition, point.type, dict(point.params)) for point in spec.grid()}
    for point, controls in matched_random_controls(grid).items():
        if len(controls) > 1:
            raise SpecError(f"{source}: neurons point {point!r} has {len(controls)} matched random controls "
                            f"({', '.join(controls)}); keep one, or give each random_neurons condition "
                            "'matched_to: <neurons condition>' and a clusters file of its own")


def _renamed_keys(conditions: Any, source: Path | str) -> Any:
    """The conditions with old key names (:data:`RENAMED_KEYS`) renamed, warning once per key."""
    import warnings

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
                warnings.warn(f"{source}: condition {name!r}: key {old!r} is deprecated, use {new!r} "
                              "(same meaning)", FutureWarning, stacklevel=3)
                condition = {(new if k == old else k): v for k, v in condition.items()}
        out.append(condition)
    return out


def _check_keys(mapping: dict, valid: set[str], where: str) -> None:
    unknown = sorted(set(mapping) - valid)
    if unknown:
        raise SpecError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; valid keys: {', '.join(sorted(valid))}")


def expand_condition(condition: dict) -> list[GridPoint]:
    """A condition with lists of alpha / sizes -> one GridPoint per combination."""
    if not isinstance(condition, dict) or "type" not in condition:
        raise SpecError(f"condition {condition!r}: expected a mapping with a 'type' "
                        f"(one of {', '.join(CONDITION_KEYS)})")
    kind = condition["type"]
    if kind not in CONDITION_KEYS:
        raise SpecError(f"condition {condition.get('name', kind)!r}: unknown type {kind!r}; "
                        f"valid types: {', '.join(CONDITION_KEYS)}")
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


# ----- execution -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class EpisodeJob:
    point: GridPoint
    task: str
    style: str
    episode: int
    seed: int

    @property
    def key(self) -> tuple[str, str, str, int]:
        return (self.point.id, self.task, self.style, self.episode)


def jobs_for(spec: ExperimentSpec) -> list[EpisodeJob]:
    """Every episode of the run, seed-major: episode i of every point, task and style before episode
    i + 1, so a run stopped early (or still going) holds balanced, paired data for every point."""
    return [EpisodeJob(point, task, style, i, spec.seed + i)
            for i in range(spec.episodes) for point in spec.grid() for task in spec.tasks
            for style in spec.styles]


def pending_jobs(spec: ExperimentSpec, out_dir: Path, finished: list[dict] | None = None) -> list[EpisodeJob]:
    """Jobs without a finished record (``finished``: the records already read, else episodes.jsonl)."""
    records = read_episodes(out_dir) if finished is None else finished
    done = {(e["condition"], e["task"], e["style"], e["episode"]) for e in records}
    return [job for job in jobs_for(spec) if job.key not in done]


_WORKER: dict[str, Any] = {}


def _init_worker(spec: ExperimentSpec, load: Any = None) -> None:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    _one_torch_thread()
    _WORKER["spec"] = spec
    _WORKER["policy"] = load_policy(spec.resolve(spec.model), spec.seed, load)
    _WORKER["envs"] = {}


def _one_torch_thread() -> None:
    """Batch-1 policies gain nothing from intra-op threads, and several workers (plus MuJoCo's
    renderer) oversubscribe the cores badly; one thread per worker is the fast setting."""
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)


def _run_job(job: EpisodeJob) -> dict:
    from rollouts.runner import run_episode

    spec, policy = _WORKER["spec"], _WORKER["policy"]
    env = _env_for(spec, policy, job.task, job.style)
    keep_frames = job.episode < spec.gifs
    try:
        with condition_context(policy, job.point, spec):
            record = run_episode(policy, env, job.seed, env.instruction, keep_frames=keep_frames)
    except VlaSteerError as err:                  # an intervention that cannot be applied
        record = {"seed": job.seed, "success": None, "length": 0, "error": f"{type(err).__name__}: {err}",
                  "actions": [], "eef_positions": [], "metrics": None}
    return _job_record(job, env.instruction, record)


def _job_record(job: EpisodeJob, instruction: str, record: dict) -> dict:
    return {"condition": job.point.id, "condition_name": job.point.condition, "condition_type": job.point.type,
            "params": dict(job.point.params), "task": job.task, "style": job.style, "episode": job.episode,
            "instruction": instruction, **record}


# ----- batched lockstep execution (rollouts.batched): workers x batch ------------------------------
#: Jobs per work item, in batches: a worker refills its batch from the item's queue, so items are a
#: few batches long (a batch drains only at an item's end); fewer where workers would go idle.
BATCHES_PER_ITEM = 4


def _batch_items(todo: list[EpisodeJob], batch: int, workers: int, exact: bool) -> list[tuple]:
    import math

    size = max(1, min(BATCHES_PER_ITEM * batch, math.ceil(len(todo) / max(1, workers))))
    return [(todo[i:i + size], batch, exact) for i in range(0, len(todo), size)]


def _run_batch_item(item: tuple) -> list[dict]:
    """A work item of batched execution: (jobs, batch, exact) -> their records (any order)."""
    jobs, batch, exact = item
    return list(_run_lockstep(jobs, batch, exact))


def _run_lockstep(jobs: list[EpisodeJob], batch: int, exact: bool):
    """Records of ``jobs`` in lockstep batches, as each finishes (the worker's policy, envs reused)."""
    from rollouts.batched import EnvPool, EpisodeRequest, LockstepRunner

    spec, policy = _WORKER["spec"], _WORKER["policy"]
    if "pool" not in _WORKER:
        _WORKER["pool"] = EnvPool(lambda key: _env_for_batch(spec, policy, *key))
    points = {job.point.id: job.point for job in jobs}
    requests = (EpisodeRequest(job.seed, (job.task, job.style), keep_frames=job.episode < spec.gifs,
                               condition=job.point.id, tag=job) for job in jobs)
    with LockstepRunner(policy, batch=batch, exact=exact, pool=_WORKER["pool"],
                        intervention=lambda point_id: condition_context(policy, points[point_id], spec)) as runner:
        for finished in runner.run(requests):
            yield _job_record(finished.request.tag, finished.instruction, finished.record)


def _env_for_batch(spec: ExperimentSpec, policy: Any, task: str, style: str):
    from rollouts.runner import make_env

    size = spec.image_size or getattr(policy, "image_size", 128)
    return make_env(spec.env, task, style, size, spec.max_steps)


def _env_for(spec: ExperimentSpec, policy: Any, task: str, style: str):
    from rollouts.runner import make_env

    key = (task, style)
    if key not in _WORKER["envs"]:
        size = spec.image_size or getattr(policy, "image_size", 128)
        _WORKER["envs"][key] = make_env(spec.env, task, style, size, spec.max_steps)
    return _WORKER["envs"][key]


def condition_context(policy: Any, point: GridPoint, spec: ExperimentSpec):
    """The intervention a grid point stands for, as a context manager around one episode."""
    from contextlib import nullcontext

    if point.type == "unsteered":
        return nullcontext()
    from steering.interventions import condition_intervention

    return condition_intervention(policy, point, spec.resolve)


def load_policy(model: str, seed: int = 0, options: Any = None):
    """'random', 'expert', or a model directory (any adapter; ``options``: its
    :class:`interp.adapters.inspect.LoadOptions`). A model other than the embedded ones (checked by
    their golden outputs as they load) must pass the cheap sanity checks first
    (:func:`interp.adapters.sanity.require_sane`: ModelError naming each failed check)."""
    if model == "random":
        from rollouts.runner import RandomPolicy

        return RandomPolicy(seed)
    if model == "expert":
        from rollouts.experts import ExpertPolicy

        return ExpertPolicy()
    from interp.adapters.inspect import LoadOptions, load_adapter
    from interp.adapters.sanity import require_sane

    options = options or LoadOptions()
    adapter = load_adapter(Path(model), options.trust_remote_code, options.unnorm_key)
    require_sane(adapter, model)
    return adapter


def run_experiment(spec: ExperimentSpec, out_dir: Path | str, workers: int = 1, quiet: bool = False,
                   executor: str = "local", address: str | None = None, overwrite: bool = False,
                   batch: int = 1, exact: bool = False, load: Any = None) -> dict:
    """Run every pending episode on the chosen executor; returns the summary (also summary.json).

    A resume checks config.json (the model's path and weights digest, the conditions and their
    files' digests, env, tasks, styles, image size, max steps, seed) and raises RunMismatchError
    naming what differs; ``overwrite`` deletes the run's files first and starts over.
    ``batch`` > 1: each worker runs that many episodes in lockstep (rollouts.batched), of any
    tasks and conditions, one batched policy call per step (``exact``: the bitwise-reproducible
    mode). ``load``: how the model directory is built (LoadOptions: --trust-remote-code,
    --unnorm-key), in the workers and in the spec's validation. One local worker streams every episode as it finishes; otherwise work items of a few
    batches go to the workers, and an item's episodes are logged when it returns.
    """
    from tqdm import tqdm

    from rollouts.spec import validate_spec

    out_dir = Path(out_dir)
    validate_spec(spec, load)           # the whole spec, before any file of the run is written
    with run_lock(out_dir):     # one writer per run directory
        _check_or_write_identity(out_dir, spec, overwrite)
        _check_or_write_spec(out_dir, spec)
        log = episode_log(out_dir)
        todo = pending_jobs(spec, out_dir, log.resume())
        total = len(jobs_for(spec))
        bar = tqdm(total=total, initial=total - len(todo), desc=f"experiment {spec.name}", unit="ep", disable=quiet)
        try:
            with log:
                for record in _records(spec, todo, workers, executor, address, batch, exact, load):
                    _save_gif(out_dir, record)
                    log.append(record)
                    bar.update(1)
                    raise_if_interrupted()
        finally:
            bar.close()
            _close_worker()             # workers=1 ran in this process: close its envs' renderers
        return write_summary(out_dir)


def _records(spec: ExperimentSpec, todo: list[EpisodeJob], workers: int, executor: str, address: str | None,
             batch: int, exact: bool, load: Any = None):
    """Every pending job's record, as the executor returns them (one at a time, or in lockstep)."""
    from vla_steer.executors import make_executor

    if batch <= 1:
        yield from make_executor(executor, workers, address).map_unordered(_init_worker, (spec, load), _run_job, todo)
        return
    if executor == "local" and workers <= 1 and todo:
        _init_worker(spec, load)
        yield from _run_lockstep(todo, batch, exact)
        return
    items = _batch_items(todo, batch, workers, exact)
    for records in make_executor(executor, workers, address).map_unordered(_init_worker, (spec, load), _run_batch_item,
                                                                            items):
        yield from records


def write_summary(out_dir: Path | str) -> dict:
    from rollouts.metrics import summarize_experiment
    from vla_steer.files import write_json_atomic

    summary = summarize_experiment(list(read_episodes(out_dir)))
    write_json_atomic(Path(out_dir) / "summary.json", summary)
    return summary


def _close_worker() -> None:
    for env in _WORKER.get("envs", {}).values():
        env.close()
    if "pool" in _WORKER:
        _WORKER["pool"].close()
    _WORKER.clear()


def _save_gif(out_dir: Path, record: dict) -> None:
    frames = record.pop("_frames", None)
    if frames:
        from rollouts.media import write_gif

        safe = record["condition"].replace("/", "_").replace("@", "_").replace(",", "_").replace("=", "")
        write_gif(frames, out_dir / "gifs" / safe / f"{record['task']}_{record['style'] or 'default'}_"
                  f"{record['episode']:03d}.gif", fps=20, scale=2)


#: Condition keys that name files (resolved against the spec's folder); their digests are recorded.
CONDITION_FILE_KEYS = ("clusters", "vectors", "sae")


def experiment_identity(spec: ExperimentSpec) -> dict:
    """What an experiment's config.json records and a resume must match (schema in README)."""
    from rollouts.runner import model_identity
    from vla_steer.files import toolkit_version, tree_sha256

    files: dict[str, str | None] = {}
    for condition in spec.conditions:
        for key in CONDITION_FILE_KEYS:
            value = condition.get(key) if isinstance(condition, dict) else None
            if isinstance(value, str):
                path = Path(spec.resolve(value)).expanduser().resolve()
                files[str(path)] = tree_sha256(path) if path.exists() else None   # spec validation reports it
    return {"kind": "experiment", "model": model_identity(spec.resolve(spec.model)), "env": spec.env,
            "tasks": list(spec.tasks), "styles": list(spec.styles), "seed": spec.seed, "max_steps": spec.max_steps,
            "image_size": spec.image_size,        # None: the policy's own (pinned by the weights digest)
            "intervention": {"conditions": spec.conditions, "files": files},
            "episodes": spec.episodes, "gifs": spec.gifs, "vla_steer_version": toolkit_version()}


def _check_or_write_identity(out_dir: Path, spec: ExperimentSpec, overwrite: bool = False) -> None:
    """Compare (or write) config.json; ``overwrite`` first deletes the run's files (after the
    identity could be computed, so a spec naming a missing model deletes nothing)."""
    from rollouts.runner import CONFIG_FILE, RESUMABLE_KEYS, RUN_FILES
    from vla_steer.files import check_or_write_identity, clear_run

    wanted = experiment_identity(spec)
    if overwrite:
        clear_run(out_dir, RUN_FILES)
    check_or_write_identity(out_dir / CONFIG_FILE, wanted, "experiment", ignore=RESUMABLE_KEYS)


def _check_or_write_spec(out_dir: Path, spec: ExperimentSpec) -> None:
    from vla_steer.files import write_json_atomic

    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "spec.json"
    wanted = {k: v for k, v in asdict(spec).items() if k not in ("episodes", "gifs", "base_dir")}
    if path.exists():
        existing = {k: v for k, v in json.loads(path.read_text()).items() if k not in ("episodes", "gifs", "base_dir")}
        if existing != wanted:
            changed = sorted(k for k in set(existing) | set(wanted) if existing.get(k) != wanted.get(k))
            raise SpecError(f"{path}: this run directory holds a different experiment (differs in "
                            f"{', '.join(changed)}); use another --out or delete it")
    write_json_atomic(path, asdict(spec))
