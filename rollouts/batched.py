"""Lockstep batched rollouts: B episodes side by side, one batched policy call per control step.

:class:`LockstepRunner` keeps up to ``batch`` episodes running, each in its own env. Every control
step it gathers the running episodes' observations (of a lane, below), makes ONE
``policy.act_batch(observations, instructions)`` call, and steps each env with its row's action.
An episode that ends (success, truncation, its step limit, or a crash) drops out and the next
pending episode takes its place (for rows that plan together, at the next planning step), so the
batch stays full until the queue runs dry; rows are independent, so no episode sees which others
shared its batch. Each record is :func:`rollouts.episode.run_episode`'s, field for field.

Lanes. With ``pipeline`` (the default) and a pool with env threads (:class:`EnvPool` ``threads``;
:func:`env_threads`: none on fewer than three cores) the rows form two lanes that take turns: while
one lane's policy call runs on the caller's thread, the other lane's envs step and render on the
pool's threads (MuJoCo and torch release the GIL). Each lane is a lockstep batch of its own (half
the rows, one policy call per step); once the queue is empty a lane with several rows more than
the other hands it some. A row's record does not depend on which lane or batch it ran in, beyond
the float summation order below. Rows that plan together (below) keep one lane: their steps
between plans call no model.

Conditions. A request may name a ``condition`` (an experiment's grid point): the runner enters
that condition's intervention (``intervention(condition)``, a row-scoped context such as
:func:`interp.hooks.row_scoped` makes) once, when its first row starts, points it at its rows
before every call (``set_rows``), and exits it when its last row ends. So one batch may mix tasks,
styles and conditions, and steering a batch is steering each of its episodes alone. A condition
whose context has episode hooks (:mod:`rollouts.episode`: ``observe``) sees each of its rows'
observations once per step, before the step's policy call, is told before every call which of its
rows holds which episode (``bind_rows``), and adds to each finished record (``end_episode``), as
in the one-episode loop.

Modes.
  default (``exact=False``) one batched call per step. A row's actions equal its episode run
      alone up to float summation order: the image encoders' convolutions sum in another order
      at another batch size (relative 1e-7 on the shipped tiny VLA; the decoder was bitwise
      batch-invariant in our checks), which changes an action only where two action bins' logits
      all but tie, and the episode then continues from another state. How often that happens is
      measured by ``benchmarks/batched_rollouts.py`` (the identity rate, RESULTS.md).
  exact (``exact=True``) the envs still run in lockstep, but the policy is called one row at a
      time with ``act``, exactly as alone: every record is bitwise the one-episode loop's. It is
      the reference for the default mode, not a fast path (the policy time is the one-episode
      loop's).

Policies without ``act_batch`` (the random floor, the scripted expert) are called row by row;
one with per-episode state (``reset`` or ``bind_env``) gets a shallow copy per row, so that state
must be (re)assigned in those methods, as :class:`rollouts.episode.RandomPolicy` and
:class:`rollouts.experts.ExpertPolicy` do. An adapter that queues planned actions (the lerobot
adapters' ``n_action_steps``) gives each row its own queue by ``episode_actor()`` instead: a copy
would record its prefix (``last_inputs``) where the shared adapter's hooks do not read it. Where
it ``can_plan_together`` (default mode), the rows whose queues ran out at a step plan in one call,
``plan_together``, each with the flow noise its episode draws alone: as with ``act_batch``, a row
then equals its episode alone up to float summation order (the vision tower's convolutions). So
that those rows are many, a freed row is refilled only at every ``n_action_steps``-th step, when
the running rows plan: all rows stay in phase and plan in one call. Nothing in an episode depends
on the step it starts at (its noise comes from its seed), so this only delays starts, by fewer
than ``n_action_steps`` steps each.
"""

from __future__ import annotations

import copy
import itertools
import time
import traceback
from collections.abc import Callable, Hashable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, ContextManager

import numpy as np

from rollouts.episode import begin_episode, episode_hooks, episode_record, read_scene
from vla_steer.errors import VlaSteerError
from vla_steer.threads import auto_threads


@dataclass(frozen=True)
class EpisodeRequest:
    """One episode to run: its seed, the env kind it runs in, and what the caller needs back."""

    seed: int
    env_key: Hashable  # rows with one key draw their envs from one pool (task, style)
    keep_frames: bool = False  # record the agentview frames (for a GIF)
    condition: Hashable | None = None  # the intervention its rows share (None: unsteered)
    tag: Any = None  # handed back with the record (episode index, job)


@dataclass(frozen=True)
class Finished:
    """A finished episode: its request, its record (run_episode's) and the instruction it ran under."""

    request: EpisodeRequest
    record: dict
    instruction: str


@dataclass
class LockstepStats:
    """Where the time went: ``policy_s`` in policy calls, ``env_s`` in env resets and steps (physics
    and both cameras' rendering; on the env thread where the pool has one, overlapping the policy),
    ``wait_s`` the policy's thread waiting for envs; ``steps`` row steps run of ``slots`` offered
    (the rest are idle rows: a lane not full)."""

    episodes: int = 0
    steps: int = 0
    slots: int = 0
    policy_calls: int = 0
    policy_s: float = 0.0
    env_s: float = 0.0
    wait_s: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return dict(vars(self))


class _Inline:
    """Runs what it is given at once, on the caller's thread; the result as a finished future."""

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args))
        except BaseException as exc:  # handed to whoever reads the result, as a thread would
            future.set_exception(exc)
        return future


_INLINE = _Inline()


def env_threads(processes: int = 1) -> int:
    """Env threads of each of ``processes`` batched workers: half its cores (at most eight), the policy
    keeping the rest; none below three cores a worker, where the policy's two torch threads beat one
    thread beside an env thread (benchmarks/end_to_end.py): then the envs step on the caller's
    thread, in one lane."""
    cores = auto_threads() // max(1, processes)
    return 0 if cores < 3 else min(8, cores // 2)


def policy_threads(processes: int = 1) -> int:
    """Torch threads of each of ``processes`` batched workers' policies: the cores the env threads leave."""
    return max(1, auto_threads() // max(1, processes) - env_threads(processes))


#: Weights above this size get one worker by default: every worker holds its own copy.
SMALL_WEIGHTS_BYTES = 1 << 30
#: Most worker processes a default gives (each holds a model and its envs' renderers).
MAX_DEFAULT_WORKERS = 8


def default_workers(episodes: int, batch: int, weights_bytes: int = 0, device: str = "cpu") -> int:
    """Worker processes of a run whose ``--workers`` is left out. A batched run on the CPU gets one
    per core (at most eight) while each still fills a batch: processes step their envs and run their
    policies side by side without sharing a GIL, and the run's last, part-empty steps run on every
    core at once instead of one (benchmarks/end_to_end.py). One-episode runs, runs on a GPU (the
    policy is one device's) and models over ``SMALL_WEIGHTS_BYTES`` (a copy per worker) get one."""
    if batch <= 1 or device != "cpu" or weights_bytes > SMALL_WEIGHTS_BYTES:
        return 1
    return max(1, min(auto_threads(), MAX_DEFAULT_WORKERS, -(-episodes // batch)))


class EnvPool:
    """Envs by key, reused across episodes (each is reset at the start of an episode).

    ``threads`` > 0: every env call (make, reset, step, render, close) runs on a thread of the pool's
    own, so that the policy (on the caller's thread) and the physics and rendering overlap (MuJoCo
    and torch release the GIL). Each env lives on the thread that made it, because a renderer's GL
    context is current on one thread: call an env only through :meth:`submit` with it.
    New envs go to the threads in turn. An env :meth:`add`-ed from outside lives on the caller's thread."""

    def __init__(self, make: Callable[[Hashable], Any], threads: int = 0):
        self.make = make
        self.free: dict[Hashable, list[Any]] = {}
        self.all: list[Any] = []
        self._threads = [ThreadPoolExecutor(1, thread_name_prefix=f"envs{i}") for i in range(threads)]
        self._home: dict[int, Any] = {}  # id(env) -> the thread it lives on
        self._made = 0

    @property
    def threaded(self) -> bool:
        return bool(self._threads)

    def home(self, env: Any) -> Any:
        """The thread ``env`` lives on (an executor: ``submit(fn, *args)``)."""
        return self._home.get(id(env), _INLINE)

    def submit(self, env: Any, fn: Callable[..., Any], *args: Any) -> Future:
        """``fn(*args)`` on ``env``'s thread (here, at once, for an env of the caller's thread), as a future."""
        return self.home(env).submit(fn, *args)

    def add(self, key: Hashable, env: Any) -> None:
        self.free.setdefault(key, []).append(env)
        self.all.append(env)

    def acquire(self, key: Hashable) -> Any:
        free = self.free.setdefault(key, [])
        if free:
            return free.pop()
        home = self._threads[self._made % len(self._threads)] if self._threads else _INLINE
        self._made += 1
        env = home.submit(self.make, key).result()
        self._home[id(env)] = home
        self.all.append(env)
        return env

    def release(self, key: Hashable, env: Any) -> None:
        self.free.setdefault(key, []).append(env)

    def close(self) -> None:
        envs, self.all = self.all, []
        self.free.clear()
        try:
            for future in [self.submit(env, env.close) for env in envs]:
                future.result()
        finally:
            for thread in self._threads:
                thread.shutdown(wait=True)
            self._threads, self._home = [], {}


@dataclass
class _Row:
    request: EpisodeRequest
    env: Any
    policy: Any
    instruction: str = ""
    key: int = 0  # names its episode to its condition's episode hooks
    obs: Any = None
    actions: list = field(default_factory=list)
    positions: list = field(default_factory=list)
    frames: list = field(default_factory=list)
    success: bool = False
    done: bool = False
    error: str | None = None
    traceback_text: str | None = None
    condition_failed: bool = False  # its condition's intervention could not be entered
    released: bool = False
    scene_start: dict | None = None  # the env's scene read-out after its reset

    def fail(self, exc: BaseException) -> None:
        self.error = f"{type(exc).__name__}: {exc}"
        self.traceback_text = traceback.format_exc(limit=4)
        self.done = True


@dataclass
class _Lane:
    """Rows that act together: up to ``size`` of them, at their own lockstep ``step``."""

    size: int
    rows: list[_Row] = field(default_factory=list)
    step: int = 0
    stepping: list[Future] = field(default_factory=list)  # its envs' step, in flight on their threads


class _Condition:
    """One condition's intervention, entered under a row scope while any of its rows runs."""

    def __init__(self, manager: Any):
        self.manager, self.rows = manager, 0
        self.hooks = episode_hooks(manager)  # None: it does not watch its episodes


class LockstepRunner:
    """Runs episode requests ``batch`` at a time in lockstep (see the module docstring).

    ``make_env(key)`` builds an env for a request's ``env_key`` (or pass a shared ``pool``);
    ``intervention(condition)`` returns the row-scoped context of a condition (one with
    ``set_rows(rows)``: :func:`interp.hooks.row_scoped`); entering it may raise VlaSteerError, which is
    recorded as that episode's error, as the one-episode path does. ``stats`` accumulates the time
    split over every :meth:`run`.
    """

    def __init__(
        self,
        policy: Any,
        make_env: Callable[[Hashable], Any] | None = None,
        batch: int = 16,
        *,
        exact: bool = False,
        intervention: Callable[[Hashable], ContextManager[Any]] | None = None,
        pool: EnvPool | None = None,
        pipeline: bool = True,
    ):
        if batch < 1:
            raise VlaSteerError(f"batch must be at least 1; got {batch}")
        if pool is None and make_env is None:
            raise VlaSteerError("LockstepRunner needs make_env or an EnvPool")
        self.policy, self.batch, self.exact = policy, int(batch), bool(exact)
        self.intervention = intervention
        if pool is None:
            pool = EnvPool(make_env, threads=env_threads() if pipeline and batch > 1 else 0)
            self._own_pool = True
        else:
            self._own_pool = False
        self.pool = pool
        self.stats = LockstepStats()
        self._conditions: dict[Hashable, _Condition] = {}
        self._stateful = hasattr(policy, "reset") or hasattr(policy, "bind_env")
        self.batched = hasattr(policy, "act_batch") and not self.exact and not self._stateful
        self._actors = hasattr(policy, "episode_actor")  # rows act with per-episode state of their own
        self.plans_together = not self.exact and bool(getattr(policy, "can_plan_together", False))
        self._episode_keys = itertools.count()
        # rows that plan together start only every n_action_steps steps, so they stay in phase
        self.start_every = int(getattr(policy, "n_action_steps", 1)) if self.plans_together else 1
        # two lanes take turns, one acting while the other's envs step on the pool's threads (a pool of
        # another kind: envs on this thread, one lane); rows that plan together keep one lane, as their
        # steps between plans call no model and one plan serves all their rows
        threaded = bool(getattr(pool, "threaded", False))
        self.lanes = 2 if pipeline and threaded and batch > 1 and not self.plans_together else 1
        self._exhausted = False

    # ---- the loop -----------------------------------------------------------------------------
    def run(self, requests: Iterable[EpisodeRequest]) -> Iterator[Finished]:
        """One :class:`Finished` per request, in the order episodes finish."""
        queue = iter(requests)
        sizes = [self.batch // self.lanes + (i < self.batch % self.lanes) for i in range(self.lanes)]
        lanes = [_Lane(size) for size in sizes]
        self._exhausted = False
        try:
            while True:
                busy = False
                for lane in lanes:
                    yield from self._collect(lane)
                    yield from self._refill(lane, queue)
                    self._balance(lane, lanes)
                    if lane.rows:
                        self._dispatch(lane)
                        busy = True
                if not busy:
                    return
        finally:
            for lane in lanes:  # abandoned (the caller stopped early): free what they hold
                for future in lane.stepping:
                    future.exception()  # its envs stop stepping before they are released
                for row in lane.rows:
                    self._release(row)

    def _collect(self, lane: _Lane) -> Iterator[Finished]:
        """Wait for the lane's envs to finish their step; its finished rows leave."""
        if lane.stepping:
            start = time.perf_counter()
            for future in lane.stepping:
                future.result()
            self.stats.wait_s += time.perf_counter() - start
            lane.stepping = []
        for row in [r for r in lane.rows if r.done]:
            lane.rows.remove(row)
            yield self._finish(row)
        if not lane.rows:
            lane.step = 0

    def _refill(self, lane: _Lane, queue: Iterator[EpisodeRequest]) -> Iterator[Finished]:
        """Start pending episodes in the lane's free rows (rows that plan together: at planning steps)."""
        while not self._exhausted and len(lane.rows) < lane.size and lane.step % self.start_every == 0:
            request = next(queue, None)
            if request is None:
                self._exhausted = True
                return
            row = self._start(request)
            if row.done:
                yield self._finish(row)
            else:
                lane.rows.append(row)

    def _balance(self, lane: _Lane, lanes: list[_Lane]) -> None:
        """Once the queue is empty, a lane holding several rows more than the other hands it some, so
        the tail's last rows still take turns. Rows that plan together stay in their lane (and phase)."""
        if not self._exhausted or self.start_every != 1 or len(lanes) < 2:
            return
        other = lanes[1] if lane is lanes[0] else lanes[0]
        while len(lane.rows) >= max(4, len(other.rows) + 2):
            other.rows.append(lane.rows.pop())  # settled: it acts with the other lane's next call

    def _dispatch(self, lane: _Lane) -> None:
        """The lane's policy call, then its envs' step on the env thread (the next lane acts meanwhile)."""
        for row in lane.rows:
            if row.request.keep_frames:
                row.frames.append(row.obs["agentview_image"])
        self._observe(lane.rows)
        actions = self._act(lane.rows)
        by_thread: dict[int, tuple[list[_Row], list[Any]]] = {}
        for row, action in zip(lane.rows, actions):
            rows, acts = by_thread.setdefault(id(self._home(row.env)), ([], []))
            rows.append(row)
            acts.append(action)
        lane.stepping = [self._submit(rows[0].env, self._step_envs, rows, acts) for rows, acts in by_thread.values()]
        lane.step += 1
        self.stats.slots += lane.size

    def _start(self, request: EpisodeRequest) -> _Row:
        env = self.pool.acquire(request.env_key)
        policy = self._episode_policy()
        row = _Row(request, env, policy, getattr(env, "instruction", ""), key=next(self._episode_keys))
        try:
            self._enter_condition(request.condition)
        except VlaSteerError as err:  # an intervention that cannot be applied
            row.error, row.done, row.condition_failed = f"{type(err).__name__}: {err}", True, True
            return row
        self._submit(env, self._begin, row).result()
        return row

    def _home(self, env: Any) -> Any:
        """The thread ``env`` lives on (a pool of another kind: the caller's)."""
        home = getattr(self.pool, "home", None)
        return _INLINE if home is None else home(env)

    def _submit(self, env: Any, fn: Callable[..., Any], *args: Any) -> Future:
        return self._home(env).submit(fn, *args)

    def _begin(self, row: _Row) -> None:
        """The episode's start (on the env thread: the env resets and renders there)."""
        start = time.perf_counter()
        try:
            row.obs = begin_episode(row.policy, row.env, row.request.seed)
            row.positions.append(row.env.eef_pos())
            row.scene_start = read_scene(row.env)
            row.done = row.env.max_steps <= 0
        except Exception as exc:
            row.fail(exc)
        self.stats.env_s += time.perf_counter() - start

    def _episode_policy(self) -> Any:
        """What one row acts with: the policy itself, or per-episode state of its own (an adapter's
        ``episode_actor``: a queue of planned actions over the shared adapter; else a shallow copy)."""
        if hasattr(self.policy, "episode_actor"):
            return self.policy.episode_actor()
        return copy.copy(self.policy) if self._stateful else self.policy

    def _step_envs(self, rows: list[_Row], actions: list[Any]) -> None:
        """Each row's env steps with its action (on the env thread where the pool has one)."""
        start = time.perf_counter()
        for row, action in zip(rows, actions):
            if row.done:  # its policy call raised
                continue
            try:
                action = np.asarray(action, dtype=np.float64).reshape(7)
                row.obs, _, success, truncated, _ = row.env.step(action)
                row.success = bool(success)
                row.actions.append(action)
                row.positions.append(row.env.eef_pos())
                row.done = bool(success or truncated) or len(row.actions) >= row.env.max_steps
            except Exception as exc:
                row.fail(exc)
        self.stats.env_s += time.perf_counter() - start
        self.stats.steps += len(rows)

    def _act(self, active: list[_Row]) -> list[Any]:
        """One action per row (None where the row's policy call raised: the row is marked failed)."""
        start = time.perf_counter()
        try:
            if self.batched:
                self._point_scopes(active)
                self.stats.policy_calls += 1
                try:
                    return list(self._act_batch(active))
                except Exception:
                    pass  # find the row(s) that raise: each alone, as run_episode would
            if self.plans_together:
                self._plan_together(active)
            out: list[Any] = []
            for row in active:
                self._point_scopes([row])
                self.stats.policy_calls += 1
                try:
                    out.append(row.policy.act(row.obs, row.instruction))
                except Exception as exc:
                    row.fail(exc)
                    out.append(None)
            return out
        finally:
            self.stats.policy_s += time.perf_counter() - start

    def _act_batch(self, active: list[_Row]) -> Any:
        """One batched call; a policy with episode actors gets each row's (its per-episode state)."""
        observations, instructions = [r.obs for r in active], [r.instruction for r in active]
        if self._actors:
            return self.policy.act_batch(observations, instructions, [r.policy for r in active])
        return self.policy.act_batch(observations, instructions)

    def _plan_together(self, active: list[_Row]) -> None:
        """The rows whose planned actions ran out plan in one policy call (``plan_together``); their acts
        then pop from their queues. If that call raises, each plans alone in its own act, as
        run_episode would, where its own error is recorded."""
        waiting = [row for row in active if not row.done and row.policy.needs_plan]
        if len(waiting) < 2:
            return
        self._point_scopes(waiting)
        self.stats.policy_calls += 1
        try:
            self.policy.plan_together(
                [row.policy for row in waiting], [row.obs for row in waiting], [row.instruction for row in waiting]
            )
        except Exception:
            pass

    def _finish(self, row: _Row) -> Finished:
        extras = self._end_episode(row)
        # the env's last state, read before it goes back to the pool (its steps are over)
        scene = None if row.scene_start is None else (row.scene_start, read_scene(row.env))
        self._release(row)
        if row.condition_failed:
            record = {
                "seed": row.request.seed,
                "success": None,
                "length": 0,
                "error": row.error,
                "actions": [],
                "eef_positions": [],
                "metrics": None,
            }
        else:
            record = episode_record(
                row.request.seed,
                row.success,
                row.actions,
                row.positions,
                row.error,
                row.traceback_text,
                row.frames if row.request.keep_frames else None,
                scene,
            )
            record.update(extras)
        self.stats.episodes += 1
        return Finished(row.request, record, row.instruction)

    def _release(self, row: _Row) -> None:
        if row.released:
            return
        row.released = True
        self.pool.release(row.request.env_key, row.env)
        if not row.condition_failed:
            self._leave_condition(row.request.condition)

    # ---- conditions ---------------------------------------------------------------------------
    def _enter_condition(self, condition: Hashable | None) -> None:
        if condition is None or self.intervention is None:
            return
        entry = self._conditions.get(condition)
        if entry is None:
            manager = self.intervention(condition)
            if not callable(getattr(manager, "set_rows", None)):
                raise TypeError(
                    f"the intervention of condition {condition!r} has no set_rows(rows): lockstep rows "
                    "need a row-scoped context (interp.hooks.row_scoped)"
                )
            manager.__enter__()
            entry = self._conditions[condition] = _Condition(manager)
        entry.rows += 1

    def _leave_condition(self, condition: Hashable | None) -> None:
        entry = self._conditions.get(condition) if condition is not None else None
        if entry is None:
            return
        entry.rows -= 1
        if entry.rows == 0:
            del self._conditions[condition]
            entry.manager.__exit__(None, None, None)

    def _point_scopes(self, rows: list[_Row]) -> None:
        """Each condition's scope names the rows of the coming call that belong to it (one that watches
        its episodes also learns which of those rows holds which episode)."""
        for condition, entry in self._conditions.items():
            mine = [i for i, row in enumerate(rows) if row.request.condition == condition]
            entry.manager.set_rows(mine)
            if entry.hooks is not None:
                entry.hooks.bind_rows({i: rows[i].key for i in mine})

    def _observe(self, rows: list[_Row]) -> None:
        """Conditions that watch their episodes see each of their rows' observation, before the step's
        policy call; a hook that raises fails that row, as a policy call would."""
        for row in rows:
            entry = self._conditions.get(row.request.condition) if row.request.condition is not None else None
            if entry is None or entry.hooks is None or row.done:
                continue
            try:
                entry.hooks.observe(row.key, row.obs)
            except Exception as exc:
                row.fail(exc)

    def _end_episode(self, row: _Row) -> dict:
        """What the row's condition adds to its record (its episode hooks' ``end_episode``)."""
        entry = self._conditions.get(row.request.condition) if row.request.condition is not None else None
        if entry is None or entry.hooks is None or row.condition_failed or row.released:
            return {}
        return dict(entry.hooks.end_episode(row.key))

    def close(self) -> None:
        """Exit any condition still entered and close the envs this runner created."""
        for condition in list(self._conditions):
            entry = self._conditions.pop(condition)
            entry.manager.__exit__(None, None, None)
        if self._own_pool:
            self.pool.close()

    def __enter__(self) -> LockstepRunner:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def run_lockstep(
    policy: Any,
    requests: Iterable[EpisodeRequest],
    make_env: Callable[[Hashable], Any],
    batch: int = 16,
    *,
    exact: bool = False,
    intervention: Callable[[Hashable], ContextManager[Any]] | None = None,
) -> list[Finished]:
    """Every request's :class:`Finished`, in finishing order; the envs are closed at the end."""
    with LockstepRunner(policy, make_env, batch, exact=exact, intervention=intervention) as runner:
        return list(runner.run(requests))
