"""Worker processes that draw their work from one queue they all share, and stream results back.

:meth:`vla_steer.executors.LocalExecutor.map_unordered` hands a worker one item at a time and gets
one result back. A lockstep batch (rollouts.batched) wants to keep drawing instead: its rows refill
as episodes end, so the batch stays full until the whole run's queue is empty and only the run's
last episodes run in a part-empty batch. Here each worker calls ``consume`` once with an iterator
of the items it draws; ``consume`` yields ``(index, result)`` as each is ready, and the results come
back to the caller in the order they are put.

Start-up is paid once per run, not per worker: workers are forked from a server process that has
imported the ``preload`` modules (multiprocessing's forkserver; spawned workers where a platform has
none), so N workers do not each import torch and transformers, which takes seconds. The server runs
no computation and opens no GL context, so the workers inherit imported modules and nothing else.

A worker that dies (killed, out of memory) loses nothing: the round ends, and every item not
returned runs again in the next one (an item whose worker died more than ``max_retries`` times is
an error). An exception raised in a worker is raised here, with the worker's traceback as a note
(an ExecutorError with that traceback where the exception cannot be sent).
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import queue
import select
import signal
import sys
import threading
import traceback
from collections.abc import Callable, Generator, Iterable, Iterator
from multiprocessing import forkserver
from typing import Any

from vla_steer.errors import VlaSteerError
from vla_steer.threads import set_torch_threads

#: Seconds between checks that the workers are alive while no result comes.
POLL_S = 0.5
#: What unpickling a message that arrived whole can raise (a class that does not rebuild from its args).
UNREADABLE = (AttributeError, ImportError, TypeError, EOFError)


class ExecutorError(VlaSteerError):
    """Parallel work that could not be completed (e.g. an item kept killing its workers)."""


def start_server(preload: Iterable[str] = ()) -> None:
    """Start the server the workers fork from (importing ``preload``) now, so that its imports run
    while the caller goes on with its own start-up (loading a model, checking a spec)."""
    context = _context(preload)
    if context.get_start_method() == "forkserver":
        forkserver.ensure_running()


def stream(
    workers: int,
    init: Callable,
    init_args: tuple,
    consume: Callable[[Iterator[tuple[int, Any]]], Iterator[tuple[int, Any]]],
    items: Iterable[Any],
    preload: Iterable[str] = (),
    max_retries: int = 2,
) -> Iterator[Any]:
    """Each of ``workers`` processes runs ``init(*init_args)``, then ``consume`` on the ``(index,
    item)`` pairs it draws from the shared queue; yields each item's result as it comes back."""
    pending = dict(enumerate(items))
    deaths = dict.fromkeys(pending, 0)
    while pending:
        before = len(pending)
        lost = yield from _round(workers, init, init_args, consume, pending, tuple(preload))
        for index in lost or ():
            deaths[index] += 1
            if deaths[index] > max_retries:
                raise ExecutorError(
                    f"item {pending[index]!r} failed {deaths[index]} times: its worker process died each time"
                )
        if lost is None and len(pending) == before:  # a worker died before it drew anything
            raise ExecutorError(f"a worker process died before it drew an item ({len(pending)} items not run)")


def _round(
    workers: int, init: Callable, init_args: tuple, consume: Callable, pending: dict[int, Any], preload: tuple
) -> Generator[Any, None, set[int] | None]:
    """Run ``pending`` (removing each item whose result comes back) until the workers finish, or
    until one dies: then every worker stops, and the items the dead one drew are returned (None
    when it drew none, an empty set when nobody died)."""
    context = _context(preload)
    jobs, results = context.Queue(), context.Queue()
    for index, item in pending.items():
        jobs.put((index, item))
    processes = {}
    for _ in range(min(workers, len(pending))):
        jobs.put(None)  # one stop per worker
        args = (init, init_args, consume, jobs, results, os.getpid())
        process = context.Process(target=_worker, args=args, daemon=True)
        process.start()
        processes[process.pid] = process
    drawn: dict[int, int] = {}  # item index -> the worker that drew it, until its result is back
    live = set(processes)
    try:
        while live:
            try:
                kind, pid, payload = results.get(timeout=POLL_S)
            except UNREADABLE as err:
                raise ExecutorError(f"a message from a worker process could not be read: {err}") from err
            except queue.Empty:
                dead = [pid for pid in live if processes[pid].exitcode not in (None, 0)]
                if dead:  # its queue writes may be torn: stop reading, rerun what is not back
                    lost = {index for index, who in drawn.items() if who in dead}
                    return lost or None
                continue
            if kind == "drew":
                drawn[payload] = pid
            elif kind == "result":
                index, result = payload
                drawn.pop(index, None)
                del pending[index]
                yield result
            elif kind == "done":
                live.discard(pid)
            elif kind == "error":
                raise payload
            else:  # "failed": the exception itself could not be sent
                raise ExecutorError(f"worker process {pid} raised:\n{payload}")
        return set()
    finally:
        _stop(processes.values(), jobs, results)


def _stop(processes: Iterable[Any], *queues: Any) -> None:
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(5)
    for q in queues:
        q.cancel_join_thread()  # items nobody will read must not hold this process at exit
        q.close()


def _worker(init: Callable, init_args: tuple, consume: Callable, jobs: Any, results: Any, run_pid: int) -> None:
    tie_to_parent(run_pid)
    set_torch_threads(1)  # the caller's init sets what it needs; never every core in every worker
    pid = os.getpid()
    try:
        init(*init_args)
        for index, result in consume(_drawn(jobs, results, pid)):
            results.put(("result", pid, (index, result)))
    except BaseException as exc:
        text = "".join(traceback.format_exception(exc))
        exc.add_note(f"(raised in worker process {pid})\n{text}")
        results.put(("error", pid, exc))  # dropped by the queue if it cannot be pickled: the text follows
        results.put(("failed", pid, text))
    else:
        results.put(("done", pid, None))
    results.close()
    results.join_thread()  # everything put is written before the process ends


def _drawn(jobs: Any, results: Any, pid: int) -> Iterator[tuple[int, Any]]:
    """The items this worker draws (it tells the caller which, before it starts each), until a stop."""
    while (job := jobs.get()) is not None:
        results.put(("drew", pid, job[0]))
        yield job


def tie_to_parent(run_pid: int | None = None) -> None:
    """End this process when the run's process dies (Linux); exit now if it already has.

    Without it, killing a run (`kill`, a CI timeout) leaves its workers computing, and writing, for
    minutes. A spawned worker's parent is the run: the kernel sends it a SIGTERM when that dies. A
    forked worker's parent is the fork server, which lives while any worker does (each holds the
    server's keep-alive pipe), so such a worker watches ``run_pid`` itself, on a thread of its own."""
    if not sys.platform.startswith("linux"):
        return
    if run_pid is not None and run_pid != os.getppid():
        _exit_with(run_pid)
        return
    PR_SET_PDEATHSIG = 1
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() == 1:  # the parent died before the call took effect
        os._exit(1)


def _exit_with(pid: int) -> None:
    """Exit this process as soon as process ``pid`` ends (a pidfd becomes readable then)."""
    try:
        watched = os.pidfd_open(pid)
    except ProcessLookupError:  # it has already ended
        os._exit(1)

    def watch() -> None:
        select.select([watched], [], [])
        os._exit(1)

    threading.Thread(target=watch, name="run-watch", daemon=True).start()


def _context(preload: Iterable[str]) -> Any:
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(preload))  # no effect once the server runs: its first preload stays
    return context
