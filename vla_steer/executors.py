"""Where parallel work runs: a local process pool or Ray, behind one interface.

Experiments, activation collection and SAE sweeps hand an executor three things: a worker
initialiser (load the model once per worker), a function of one item, and the items. Results come
back unordered, to the caller's process, which alone writes them to disk: so a run resumes the same
way whichever executor produced it. Both executors survive a worker that dies mid-item: its items
are run again by another worker, and items already returned are never repeated.

Lockstep batches use :meth:`LocalExecutor.stream` instead (:mod:`vla_steer.shared_queue`): each
worker draws from one queue of the whole run, and results stream back as they finish.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator

from vla_steer import shared_queue
from vla_steer.errors import UnknownNameError
from vla_steer.shared_queue import ExecutorError, tie_to_parent
from vla_steer.threads import set_torch_threads

EXECUTORS = ("local", "ray")


@dataclass
class LocalExecutor:
    """A process pool (spawned, so each worker starts clean); workers=1 runs in this process."""

    workers: int = 1
    max_retries: int = 2

    def map_unordered(self, init: Callable, init_args: tuple, fn: Callable, items: Iterable) -> Iterator[Any]:
        items = list(items)
        if not items:
            return
        if self.workers <= 1:
            init(*init_args)
            yield from map(fn, items)
            return
        yield from self._pool_map(init, init_args, fn, items)

    def stream(
        self, init: Callable, init_args: tuple, consume: Callable, items: Iterable, preload: Iterable[str] = ()
    ) -> Iterator[Any]:
        """``consume`` (an iterator of ``(index, item)`` -> ``(index, result)`` pairs) once per worker,
        on the items it draws from one shared queue; each result as it comes (shared_queue.stream).
        One worker runs in this process."""
        items = list(items)
        if self.workers <= 1:
            if items:
                init(*init_args)
                yield from (result for _, result in consume(enumerate(items)))
            return
        yield from shared_queue.stream(self.workers, init, init_args, consume, items, preload, self.max_retries)

    def _pool_map(self, init: Callable, init_args: tuple, fn: Callable, items: list) -> Iterator[Any]:
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
        from concurrent.futures.process import BrokenProcessPool
        from multiprocessing import get_context

        pending = dict(enumerate(items))
        attempts = {i: 0 for i in pending}
        while pending:
            with ProcessPoolExecutor(
                self.workers, mp_context=get_context("spawn"), initializer=_pool_worker_init, initargs=(init, init_args)
            ) as pool:
                futures = {pool.submit(fn, item): i for i, item in pending.items()}
                try:
                    while futures:
                        done, _ = wait(futures, return_when=FIRST_COMPLETED)
                        for future in done:
                            i = futures.pop(future)
                            result = future.result()
                            del pending[i]
                            yield result
                except BrokenProcessPool:
                    # A worker died (killed, out of memory): rerun what had not come back.
                    for i in pending:
                        attempts[i] += 1
                        if attempts[i] > self.max_retries:
                            raise ExecutorError(
                                f"item {pending[i]!r} failed {attempts[i]} times: its worker process died each time"
                            ) from None


def _pool_worker_init(init: Callable, init_args: tuple) -> None:
    """Tie the worker's life to its parent's (shared_queue.tie_to_parent), give it one torch
    thread, then run the caller's initialiser.

    Without the one thread, N workers each take every core's worth of intra-op threads and
    oversubscribe the machine (the experiment runner pins one thread for the same reason;
    collection and sweep workers did not)."""
    tie_to_parent()
    set_torch_threads(1)
    init(*init_args)


@dataclass
class RayExecutor:
    """One model-holding Ray actor per worker; actors that die are restarted and their item retried."""

    workers: int = 2
    address: str | None = None  # None: start a local Ray instance with `workers` CPUs
    num_gpus_per_worker: float | None = None  # None: 1 when the cluster has GPUs, else 0

    def map_unordered(self, init: Callable, init_args: tuple, fn: Callable, items: Iterable) -> Iterator[Any]:
        import ray

        items = list(items)
        if not items:
            return
        started_here = self._connect(ray)
        try:
            actors = self._actors(ray, init, init_args)
            yield from self._dispatch(ray, actors, fn, items)
        finally:
            if started_here:
                ray.shutdown()

    def _connect(self, ray) -> bool:
        if ray.is_initialized():
            return False
        if self.address:
            _probe_ray_address(self.address)
            try:
                ray.init(address=self.address, log_to_driver=False)
            except (ConnectionError, TimeoutError) as err:
                reason = " ".join(str(err).split(". ")[0].split())
                raise ExecutorError(
                    f"--address {self.address}: no Ray cluster to connect to ({reason}); start one "
                    "with `ray start --head`, or leave --address out to start a local Ray"
                ) from None
        else:
            ray.init(num_cpus=self.workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
        return True

    def _actors(self, ray, init: Callable, init_args: tuple) -> list:
        gpus = self.num_gpus_per_worker
        if gpus is None:
            gpus = 1 if ray.cluster_resources().get("GPU", 0) >= self.workers else 0
        worker_class = ray.remote(num_cpus=1, num_gpus=gpus, max_restarts=-1, max_task_retries=-1)(_RayWorker)
        return [worker_class.remote(init, init_args) for _ in range(self.workers)]

    def _dispatch(self, ray, actors: list, fn: Callable, items: list) -> Iterator[Any]:
        queue = list(reversed(items))
        running: dict[Any, Any] = {}  # object ref -> actor
        for actor in actors:
            if queue:
                running[actor.run.remote(fn, queue.pop())] = actor
        while running:
            done, _ = ray.wait(list(running), num_returns=1)
            actor = running.pop(done[0])
            result = ray.get(done[0])
            if queue:
                running[actor.run.remote(fn, queue.pop())] = actor
            yield result


def _probe_ray_address(address: str, timeout: float = 3.0) -> None:
    """A host:port address where nothing listens fails here at once (ray.init would retry for
    minutes); 'auto' is left to Ray, which fails fast when no cluster is running."""
    import socket

    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as err:
        raise ExecutorError(
            f"--address {address}: no Ray cluster answers at {host}:{port} "
            f"({err.strerror or type(err).__name__}); start one with `ray start --head`, "
            "or leave --address out to start a local Ray"
        ) from None


class _RayWorker:
    """Runs the initialiser once (again after a restart), then items one at a time."""

    def __init__(self, init: Callable, init_args: tuple):
        init(*init_args)

    def run(self, fn: Callable, item: Any) -> Any:
        return fn(item)

    def pid(self) -> int:
        import os

        return os.getpid()


def make_executor(name: str = "local", workers: int = 1, address: str | None = None) -> LocalExecutor | RayExecutor:
    if name == "local":
        return LocalExecutor(workers)
    if name == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ExecutorError("the ray executor needs the optional extra: pip install 'vla-steer[ray]'") from None
        return RayExecutor(workers, None if address in (None, "", "local") else address)
    raise UnknownNameError("executor", name, EXECUTORS)
