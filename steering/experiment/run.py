"""Running an experiment: conditions x tasks x episodes with paired seeds, in parallel, resumable.

A spec (:mod:`steering.experiment.spec`) names a model, tasks, episodes and conditions. Episode i
of a task starts from seed `seed + i` under EVERY point, so any two conditions are compared pair by
pair. Workers are processes that each load the
model once; the main process is the only writer of `episodes.jsonl`, which makes resuming safe:
finished (point, task, style, episode) keys are skipped.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

from interp.adapters.loader import load_policy
from interp.hooks import row_scoped
from rollouts.batched import EnvPool, EpisodeRequest, LockstepRunner, env_threads, policy_threads
from rollouts.episode import make_env, run_episode
from rollouts.media import write_gif
from rollouts.metrics import summarize_experiment
from rollouts.multiple_tests import family_from_mapping
from rollouts.runner import (
    CONFIG_FILE,
    RESUMABLE_KEYS,
    RUN_FILES,
    episode_log,
    model_identity,
    read_episodes,
)
from steering.experiment.conditions import condition_context
from steering.experiment.spec import ExperimentSpec, GridPoint, SpecError
from steering.experiment.validation import validate_spec
from vla_steer.errors import VlaSteerError
from vla_steer.executors import make_executor
from vla_steer.files import (
    check_or_write_identity,
    clear_run,
    read_json_object,
    run_lock,
    toolkit_version,
    tree_sha256,
    write_json_atomic,
)
from vla_steer.interrupts import raise_if_interrupted
from vla_steer.threads import set_torch_threads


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
    return [
        EpisodeJob(point, task, style, i, spec.seed + i)
        for i in range(spec.episodes)
        for point in spec.grid()
        for task in spec.tasks
        for style in spec.styles
    ]


def pending_jobs(spec: ExperimentSpec, out_dir: Path, finished: list[dict] | None = None) -> list[EpisodeJob]:
    """Jobs without a finished record (``finished``: the records already read, else episodes.jsonl)."""
    records = read_episodes(out_dir) if finished is None else finished
    done = {(e["condition"], e["task"], e["style"], e["episode"]) for e in records}
    return [job for job in jobs_for(spec) if job.key not in done]


_WORKER: dict[str, Any] = {}
#: What the workers of a batched run import once, in the server they fork from (shared_queue): the
#: runner and the model stacks the shipped models are built on (transformers' take seconds).
WORKER_PRELOAD = (
    "steering.experiment.run",
    "transformers.models.llama.modeling_llama",
    "transformers.models.gemma.modeling_gemma",
)


def _init_worker(spec: ExperimentSpec, load: Any = None, threads: int = 1, processes: int = 1) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    set_torch_threads(threads)
    _WORKER["spec"] = spec
    _WORKER["policy"] = load_policy(spec.resolve(spec.model), spec.seed, load)
    _WORKER["envs"] = {}
    _WORKER["env_threads"] = env_threads(processes)


def _worker_threads(batch: int, workers: int) -> int:
    """Torch threads per worker: one for batch-1 episodes (they gain nothing from intra-op threads,
    and several workers oversubscribe the cores badly); batched, the cores its env threads leave."""
    return 1 if batch <= 1 else policy_threads(workers)


def _run_job(job: EpisodeJob) -> dict:
    spec, policy = _WORKER["spec"], _WORKER["policy"]
    env = _env_for(spec, policy, job.task, job.style)
    keep_frames = job.episode < spec.gifs
    try:
        context = condition_context(policy, job.point, spec)
        with context:  # a feedback condition watches the episode through it (rollouts.episode's hooks)
            record = run_episode(policy, env, job.seed, env.instruction, keep_frames=keep_frames, observer=context)
    except VlaSteerError as err:  # an intervention that cannot be applied
        record = {
            "seed": job.seed,
            "success": None,
            "length": 0,
            "error": f"{type(err).__name__}: {err}",
            "actions": [],
            "eef_positions": [],
            "metrics": None,
        }
    return _job_record(job, env.instruction, record)


def _job_record(job: EpisodeJob, instruction: str, record: dict) -> dict:
    return {
        "condition": job.point.id,
        "condition_name": job.point.condition,
        "condition_type": job.point.type,
        "params": dict(job.point.params),
        "task": job.task,
        "style": job.style,
        "episode": job.episode,
        "instruction": instruction,
        **record,
    }


# ----- batched lockstep execution (rollouts.batched): workers x batch ------------------------------
#: Jobs per work item on Ray, in batches: a worker refills its batch from the item's queue, so items
#: are a few batches long (a batch drains only at an item's end); fewer where workers would go idle.
BATCHES_PER_ITEM = 4


def _batch_items(todo: list[EpisodeJob], batch: int, workers: int, exact: bool) -> list[tuple]:
    import math

    size = max(1, min(BATCHES_PER_ITEM * batch, math.ceil(len(todo) / max(1, workers))))
    return [(todo[i : i + size], batch, exact) for i in range(0, len(todo), size)]


def _run_batch_item(item: tuple) -> list[dict]:
    """A work item of batched execution on Ray: (jobs, batch, exact) -> their records (any order)."""
    jobs, batch, exact = item
    return [record for _, record in _run_lockstep(enumerate(jobs), batch, exact)]


def _run_lockstep(jobs: Iterable[tuple[Any, EpisodeJob]], batch: int, exact: bool) -> Iterator[tuple[Any, dict]]:
    """``(key, job)`` pairs -> ``(key, record)`` in lockstep batches, as each finishes (the worker's
    policy, envs reused); ``jobs`` (a local worker's: what it draws from the run's queue) is drawn
    from only as rows free up."""
    spec, policy = _WORKER["spec"], _WORKER["policy"]
    if "pool" not in _WORKER:
        _WORKER["pool"] = EnvPool(lambda key: _env_for_batch(spec, policy, *key), threads=_WORKER["env_threads"])
    points: dict[str, GridPoint] = {}

    def requests() -> Iterator[EpisodeRequest]:
        for key, job in jobs:
            points[job.point.id] = job.point
            yield EpisodeRequest(
                job.seed,
                (job.task, job.style),
                keep_frames=job.episode < spec.gifs,
                condition=job.point.id,
                tag=(key, job),
            )

    with LockstepRunner(
        policy,
        batch=batch,
        exact=exact,
        pool=_WORKER["pool"],
        intervention=row_scoped(policy, lambda point_id: condition_context(policy, points[point_id], spec)),
    ) as runner:
        for finished in runner.run(requests()):
            key, job = finished.request.tag
            yield key, _job_record(job, finished.instruction, finished.record)


def _env_for_batch(spec: ExperimentSpec, policy: Any, task: str, style: str):
    size = spec.image_size or getattr(policy, "image_size", 128)
    return make_env(spec.env, task, style, size, spec.max_steps)


def _env_for(spec: ExperimentSpec, policy: Any, task: str, style: str):
    key = (task, style)
    if key not in _WORKER["envs"]:
        size = spec.image_size or getattr(policy, "image_size", 128)
        _WORKER["envs"][key] = make_env(spec.env, task, style, size, spec.max_steps)
    return _WORKER["envs"][key]


def run_experiment(
    spec: ExperimentSpec,
    out_dir: Path | str,
    workers: int = 1,
    quiet: bool = False,
    executor: str = "local",
    address: str | None = None,
    overwrite: bool = False,
    batch: int = 1,
    exact: bool = False,
    load: Any = None,
    allow_mismatch: bool = False,
) -> dict:
    """Run every pending episode on the chosen executor; returns the summary (also summary.json).

    A resume checks config.json (the model's path and weights digest, the conditions and their
    files' digests, env, tasks, styles, image size, max steps, seed) and raises RunMismatchError
    naming what differs; ``overwrite`` deletes the run's files first and starts over.
    ``batch`` > 1: each worker runs that many episodes in lockstep (rollouts.batched), of any
    tasks and conditions, one batched policy call per step (``exact``: the bitwise-reproducible
    mode). ``load``: how the model directory is built (LoadOptions: --trust-remote-code,
    --unnorm-key), in the workers and in the spec's validation. Local workers (or the one in this
    process) log every episode as it finishes, batched ones drawing from the run's one queue; on Ray,
    work items of a few batches go to the workers, and an item's episodes are logged when it returns.
    ``allow_mismatch``: use an artifact made elsewhere (an SAE trained at another layer, a steering
    spec derived on another model); config.json records it.
    """
    from tqdm import tqdm

    out_dir = Path(out_dir)
    validate_spec(spec, load, allow_mismatch)  # the whole spec, before any file of the run is written
    with run_lock(out_dir):  # one writer per run directory
        _check_or_write_identity(out_dir, spec, overwrite, allow_mismatch)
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
            _close_worker()  # workers=1 ran in this process: close its envs' renderers
        return write_summary(out_dir, spec.family)


def _records(
    spec: ExperimentSpec,
    todo: list[EpisodeJob],
    workers: int,
    executor: str,
    address: str | None,
    batch: int,
    exact: bool,
    load: Any = None,
):
    """Every pending job's record, as the executor returns them (one at a time, or in lockstep)."""
    if batch <= 1:
        yield from make_executor(executor, workers, address).map_unordered(
            _init_worker, (spec, load, 1), _run_job, todo
        )
        return
    if executor == "local" and workers <= 1 and todo:
        _init_worker(spec, load, _worker_threads(batch, 1))
        yield from (record for _, record in _run_lockstep(enumerate(todo), batch, exact))
        return
    init_args = (spec, load, _worker_threads(batch, workers), workers)
    if executor == "local":  # every worker draws from the run's one queue: batches stay full to its end
        consume = partial(_run_lockstep, batch=batch, exact=exact)
        yield from make_executor(executor, workers).stream(_init_worker, init_args, consume, todo, WORKER_PRELOAD)
        return
    for records in make_executor(executor, workers, address).map_unordered(
        _init_worker, init_args, _run_batch_item, _batch_items(todo, batch, workers, exact)
    ):
        yield from records


def write_summary(out_dir: Path | str, family: dict | None = None) -> dict:
    """summary.json of a run's episodes, its p-values adjusted across ``family`` (the spec's)."""
    summary = summarize_experiment(list(read_episodes(out_dir)), family=family_from_mapping(family))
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
        safe = record["condition"].replace("/", "_").replace("@", "_").replace(",", "_").replace("=", "")
        write_gif(
            frames,
            out_dir / "gifs" / safe / f"{record['task']}_{record['style'] or 'default'}_{record['episode']:03d}.gif",
            fps=20,
            scale=2,
        )


#: Condition keys that name files (resolved against the spec's folder); their digests are recorded.
CONDITION_FILE_KEYS = ("clusters", "vectors", "sae")


def experiment_identity(spec: ExperimentSpec, allow_mismatch: bool = False) -> dict:
    """What an experiment's config.json records and a resume must match (schema in README);
    ``allow_mismatch`` is recorded only when given."""
    files: dict[str, str | None] = {}
    for condition in spec.conditions:
        for key in CONDITION_FILE_KEYS:
            value = condition.get(key) if isinstance(condition, dict) else None
            if isinstance(value, str):
                path = Path(spec.resolve(value)).expanduser().resolve()
                files[str(path)] = tree_sha256(path) if path.exists() else None  # spec validation reports it
    return {
        "kind": "experiment",
        "model": model_identity(spec.resolve(spec.model)),
        "env": spec.env,
        "tasks": list(spec.tasks),
        "styles": list(spec.styles),
        "seed": spec.seed,
        "max_steps": spec.max_steps,
        "image_size": spec.image_size,  # None: the policy's own (pinned by the weights digest)
        "intervention": {"conditions": spec.conditions, "files": files},
        "episodes": spec.episodes,
        "gifs": spec.gifs,
        "vla_steer_version": toolkit_version(),
        **({"allow_mismatch": True} if allow_mismatch else {}),
    }


def _check_or_write_identity(
    out_dir: Path, spec: ExperimentSpec, overwrite: bool = False, allow_mismatch: bool = False
) -> None:
    """Compare (or write) config.json; ``overwrite`` first deletes the run's files (after the
    identity could be computed, so a spec naming a missing model deletes nothing)."""
    wanted = experiment_identity(spec, allow_mismatch)
    if overwrite:
        clear_run(out_dir, RUN_FILES)
    check_or_write_identity(out_dir / CONFIG_FILE, wanted, "experiment", ignore=RESUMABLE_KEYS)


def _check_or_write_spec(out_dir: Path, spec: ExperimentSpec) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "spec.json"
    wanted = {k: v for k, v in asdict(spec).items() if k not in ("episodes", "gifs", "base_dir")}
    if path.exists():
        existing = {
            k: v for k, v in read_json_object(path, SpecError).items() if k not in ("episodes", "gifs", "base_dir")
        }
        existing.setdefault("family", None)  # written before specs declared a family
        if existing != wanted:
            changed = sorted(k for k in set(existing) | set(wanted) if existing.get(k) != wanted.get(k))
            raise SpecError(
                f"{path}: this run directory holds a different experiment (differs in "
                f"{', '.join(changed)}); use another --out or delete it"
            )
    write_json_atomic(path, asdict(spec))
