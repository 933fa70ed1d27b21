"""Closed-loop evaluation: seeded episodes of any policy in the tabletop env.

A policy is what :mod:`rollouts.episode` describes. Episode i uses seed `seed + i`, so two policies
evaluated with the same seed start from the same states.

Results stream into `episodes.jsonl` (one line per finished episode, flushed), so an interrupted
run resumes where it stopped; a crashed episode is recorded with its error and counted apart.
`config.json` records what the run is of (the model's resolved path and weights digest, env, task,
style, image size, max steps, seed); a resume with anything else there is refused.

``evaluate(..., batch=B)`` runs B episodes side by side in lockstep (:mod:`rollouts.batched`: one
batched policy call per control step where the policy has ``act_batch``); with ``workers``, that in
each of several processes, which draw the episodes from one queue (:mod:`vla_steer.shared_queue`).
Batch size and workers are execution settings: a resume may change them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from contextlib import closing, nullcontext
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, ContextManager, Iterator

import numpy as np

from rollouts import tasks as T
from rollouts.batched import EnvPool, EpisodeRequest, LockstepRunner, env_threads, policy_threads
from rollouts.episode import Policy, episode_hooks, make_env, run_episode
from rollouts.media import write_gif
from rollouts.metrics import summarize
from vla_steer.errors import ModelError
from vla_steer.executors import LocalExecutor
from vla_steer.files import (
    JsonlLog,
    check_or_write_identity,
    clear_run,
    run_lock,
    toolkit_version,
    weights_sha256,
    write_json_atomic,
)
from vla_steer.threads import set_torch_threads

EPISODES_FILE = "episodes.jsonl"
CONFIG_FILE = "config.json"
#: What ``--overwrite`` removes from a run directory before starting over (nothing else is touched).
RUN_FILES = (EPISODES_FILE, "summary.json", CONFIG_FILE, "spec.json", "report.html", "gifs")
#: config.json keys a resume may change: more episodes or GIFs may be added, the toolkit may be newer.
RESUMABLE_KEYS = ("episodes", "gifs", "vla_steer_version")
BUILTIN_MODELS = ("random", "expert")


@dataclass(frozen=True)
class EvalConfig:
    task: str
    style: str = ""
    episodes: int = 50
    seed: int = 0
    max_steps: int | None = 400  # None: the env's own (LIBERO: per suite)
    image_size: int = 128
    gifs: int = 0  # save a GIF of the first `gifs` episodes
    env: str = "tabletop"  # or "libero:<suite>[:<task>]"

    def __post_init__(self) -> None:
        if self.env == "tabletop":
            T.parse_style(self.style, self.task)


@dataclass(frozen=True)
class Workers:
    """Worker processes of a batched evaluation: how many, and how each builds its own policy.

    ``setup()`` (picklable: a module-level function or a partial of one) returns ``(policy,
    intervention)``, as the caller built them (``intervention`` None when unsteered); ``preload``
    names the modules the workers import once, before they fork (:func:`vla_steer.shared_queue.stream`).
    """

    count: int
    setup: Callable[[], tuple[Policy, Callable[[], ContextManager[Any]] | None]]
    preload: tuple[str, ...] = field(default=())


def evaluate(
    policy: Policy,
    config: EvalConfig,
    out_dir: Path | str,
    quiet: bool = False,
    *,
    model: str | Path | None = None,
    overwrite: bool = False,
    batch: int = 1,
    exact: bool = False,
    intervention: Callable[[], ContextManager[Any]] | None = None,
    intervention_identity: dict | None = None,
    workers: Workers | None = None,
) -> dict:
    """Run `config.episodes` episodes into out_dir (episodes.jsonl, summary.json, gifs/); resumable.

    ``model`` names what `policy` was loaded from (a directory, 'random' or 'expert'), so that
    config.json records its resolved path and weights digest; a resume of a run made with another
    model or settings raises RunMismatchError. ``overwrite`` deletes the run's files first.
    ``batch`` > 1 runs that many episodes in lockstep (rollouts.batched; ``exact``: its
    bitwise-reproducible mode); episodes are then logged in the order they finish.
    ``intervention()`` (e.g. a steering spec's, ``vla-steer evaluate --steer``) returns the context
    every episode runs inside; ``intervention_identity`` is what config.json records of it.
    ``workers``: the episodes run in those processes (lockstep batches of ``batch`` rows), each with
    the policy and intervention its ``setup`` builds, the same as ``policy`` and ``intervention``.
    """
    out_dir = Path(out_dir)
    # the env first: its errors (env name, task, style) come before anything is written into out_dir
    env = make_env(config.env, config.task, config.style, _image_size(policy, config), config.max_steps)
    try:
        execution = _Execution(batch, exact, intervention, workers)
        return _evaluate_into(env, policy, config, out_dir, quiet, model, overwrite, execution, intervention_identity)
    finally:
        env.close()


def _evaluate_into(
    env,
    policy: Policy,
    config: EvalConfig,
    out_dir: Path,
    quiet: bool,
    model: str | Path | None,
    overwrite: bool,
    execution: _Execution,
    intervention_identity: dict | None,
) -> dict:
    from tqdm import tqdm

    with run_lock(out_dir):  # one writer per run directory
        _check_or_write_config(out_dir, config, policy, model, overwrite, intervention_identity)
        log = episode_log(out_dir)
        done = {r["episode"]: r for r in log.resume()}
        bar = tqdm(total=config.episodes, initial=len(done), desc=f"evaluate {config.task}", unit="ep", disable=quiet)
        try:
            pending = [i for i in range(config.episodes) if i not in done]
            with log, closing(_episodes(policy, env, config, pending, execution)) as episodes:
                for i, record in episodes:
                    frames = record.pop("_frames", None)
                    if frames:
                        write_gif(frames, out_dir / "gifs" / f"episode_{i:03d}.gif", fps=20, scale=2)
                    record = {
                        "episode": i,
                        "task": config.task,
                        "style": config.style,
                        "instruction": env.instruction,
                        **record,
                    }
                    log.append(record)
                    done[i] = record
                    bar.update(1)
                    bar.set_postfix(success=f"{np.mean([bool(r['success']) for r in done.values()]):.2f}")
        finally:
            bar.close()
        summary = summarize([done[i] for i in sorted(done)], seed=config.seed)
        summary.update({"task": config.task, "style": config.style, "env": config.env})
        write_json_atomic(out_dir / "summary.json", summary)
        return summary


@dataclass(frozen=True)
class _Execution:
    """How an evaluation's episodes run: evaluate's arguments of that name."""

    batch: int = 1
    exact: bool = False
    intervention: Callable[[], ContextManager[Any]] | None = None
    workers: Workers | None = None


def _episodes(
    policy: Policy, env, config: EvalConfig, pending: list[int], execution: _Execution
) -> Iterator[tuple[int, dict]]:
    """(episode index, record) of each pending episode: one at a time in ``env``, or in lockstep
    (in this process, or in worker processes); under the intervention where given."""
    batch, exact, intervention, workers = execution.batch, execution.exact, execution.intervention, execution.workers
    if workers is not None and workers.count > 1:  # lockstep batches of ``batch`` rows (1 included)
        init_args = (workers.setup, config, workers.count)
        consume = partial(_worker_episodes, batch=batch, exact=exact)
        yield from LocalExecutor(workers.count).stream(_init_worker, init_args, consume, pending, workers.preload)
        return
    if batch <= 1:
        context = intervention() if intervention is not None else nullcontext()
        with context:
            for i in pending:
                seed, frames = config.seed + i, i < config.gifs
                yield i, run_episode(policy, env, seed, env.instruction, keep_frames=frames, observer=context)
        return
    # the pool's envs live on its thread (a renderer stays on the thread that made it), so the env
    # made here, perhaps already rendered on this one, is not lent to it
    lockstep = _Lockstep(policy, intervention, config, env_threads())
    yield from (record for _, record in _lockstep_episodes(((i, i) for i in pending), batch, exact, lockstep))


@dataclass(frozen=True)
class _Lockstep:
    """What an evaluation's lockstep episodes run with."""

    policy: Policy
    intervention: Callable[[], ContextManager[Any]] | None
    config: EvalConfig
    env_threads: int


#: A worker process's :class:`_Lockstep` (its initialiser builds it).
_WORKER: dict[str, _Lockstep] = {}


def _init_worker(setup: Callable, config: EvalConfig, processes: int) -> None:
    set_torch_threads(policy_threads(processes))
    policy, intervention = setup()
    _WORKER["lockstep"] = _Lockstep(policy, intervention, config, env_threads(processes))


def _worker_episodes(drawn: Iterable[tuple[int, int]], batch: int, exact: bool) -> Iterator[tuple[int, Any]]:
    """A worker's share of an evaluation: the episodes it draws from the run's queue."""
    yield from _lockstep_episodes(drawn, batch, exact, _WORKER["lockstep"])


def _lockstep_episodes(
    drawn: Iterable[tuple[Any, int]], batch: int, exact: bool, run: _Lockstep
) -> Iterator[tuple[Any, tuple[int, dict]]]:
    """``(key, episode index)`` pairs -> ``(key, (episode index, record))`` in lockstep, as each finishes."""
    policy, intervention, config = run.policy, run.intervention, run.config
    size = _image_size(policy, config)
    pool = EnvPool(
        lambda key: make_env(config.env, config.task, config.style, size, config.max_steps), threads=run.env_threads
    )
    condition = None if intervention is None else "steer"
    requests = (
        EpisodeRequest(config.seed + i, None, keep_frames=i < config.gifs, condition=condition, tag=(key, i))
        for key, i in drawn
    )
    with LockstepRunner(
        policy,
        batch=batch,
        exact=exact,
        pool=pool,
        intervention=None if intervention is None else lambda _: _EveryRow(intervention()),
    ) as runner:
        try:
            for finished in runner.run(requests):
                key, i = finished.request.tag
                yield key, (i, finished.record)
        finally:
            pool.close()


class _EveryRow:
    """Every row of an evaluation shares its one intervention: the context acts on the whole batch.
    Its episode hooks (rollouts.episode), where it has them, are the context's own."""

    def __init__(self, manager: ContextManager[Any]) -> None:
        self.manager = manager
        hooks = episode_hooks(manager)
        if hooks is not None:
            self.observe, self.bind_rows, self.end_episode = hooks.observe, hooks.bind_rows, hooks.end_episode

    def set_rows(self, rows: Any) -> None:
        pass

    def __enter__(self) -> Any:
        return self.manager.__enter__()

    def __exit__(self, *exc: Any) -> Any:
        return self.manager.__exit__(*exc)


def read_episodes(out_dir: Path | str) -> Iterator[dict]:
    """Finished episodes of a run; a torn last line (the run was killed mid-write) is skipped."""
    return episode_log(out_dir).read()


def episode_log(out_dir: Path | str) -> JsonlLog:
    """The one append-and-resume path of `episodes.jsonl` (evaluate and run_experiment): `resume()`
    cuts a torn last line and returns the finished episodes; `with log: log.append(record)`."""
    return JsonlLog(Path(out_dir) / EPISODES_FILE, "episode")


def model_identity(model: str | Path | None, policy: Any = None) -> dict[str, Any]:
    """What a run records about its model: its name, resolved path and weights' digest.

    'random' and 'expert' have no files (their seed is recorded with the run); a policy passed
    without a name is recorded by its kind only.
    """
    if model is None:
        return {"name": _policy_name(policy) if policy is not None else None, "path": None, "weights_sha256": None}
    if str(model) in BUILTIN_MODELS:
        return {"name": str(model), "path": None, "weights_sha256": None}
    path = Path(model).expanduser().resolve()
    if not path.exists():
        raise ModelError(f"model directory not found: {model}")
    return {"name": path.name, "path": str(path), "weights_sha256": weights_sha256(path)}


def _image_size(policy: Policy, config: EvalConfig) -> int:
    return getattr(policy, "image_size", config.image_size)


def _check_or_write_config(
    out_dir: Path,
    config: EvalConfig,
    policy: Policy,
    model: str | Path | None = None,
    overwrite: bool = False,
    intervention: dict | None = None,
) -> None:
    """A run directory belongs to one model, config and intervention (more episodes may be added):
    mixing would corrupt it."""
    wanted = {
        "kind": "evaluate",
        **asdict(config),
        "image_size": _image_size(policy, config),
        "policy": _policy_name(policy),
        "model": model_identity(model, policy),
        "intervention": intervention,
        "vla_steer_version": toolkit_version(),
    }
    if overwrite:
        clear_run(out_dir, RUN_FILES)
    check_or_write_identity(out_dir / CONFIG_FILE, wanted, "evaluation", ignore=RESUMABLE_KEYS)


def _policy_name(policy: Policy) -> str:
    return getattr(policy, "name", None) or type(policy).__name__
