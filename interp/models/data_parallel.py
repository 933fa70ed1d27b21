"""Data-parallel training on the CPU's cores: one process per core, gradients averaged by gloo.

Why not torch's threads: the tiny models' steps are made of many small ops, which a second
intra-op thread speeds up less than a second process on half of each batch does
(benchmarks/pi05_train_step.py measures both). Every worker holds the whole model, takes its own share
of the batch (every worker draws the whole batch from the run's one random stream and keeps its rows), and
after each backward pass all workers average their gradients (one all-reduce of the flattened
gradients), so every optimiser step sees the whole batch, the one a single process would draw, and the
workers' weights stay equal bit for bit (checked at the end of a run by :meth:`Team.check_in_sync`).

A :class:`Team` of one (:meth:`Team.solo`) is the plain single-process run: no collective is called,
and its random stream is the one every worker of a larger team draws from (:meth:`Team.generator`).
"""

from __future__ import annotations

import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import torch
from torch import nn

from vla_steer.errors import VlaSteerError
from vla_steer.threads import set_torch_threads


@dataclass(frozen=True)
class Team:
    """This process's place among the run's workers."""

    rank: int = 0
    size: int = 1

    @classmethod
    def solo(cls) -> "Team":
        return cls()

    @property
    def leads(self) -> bool:
        """Rank 0 shows progress and writes the files."""
        return self.rank == 0

    def share(self, batch: int, what: str) -> int:
        """This worker's part of a ``batch``-sized step (the parts are equal, so their mean is the batch's)."""
        if batch % self.size:
            raise VlaSteerError(
                f"{what} {batch} does not split into {self.size} equal parts (one per worker); "
                f"use a multiple of {self.size}"
            )
        return batch // self.size

    def generator(self, seed: int) -> torch.Generator:
        """The run's random stream, the same in every worker: each draws the whole batch's values (row
        indices, noise) from it and keeps its own rows (:meth:`mine`), so a seed fixes the run's draws
        whatever the worker count, and a team trains the run one process would, up to float rounding."""
        return torch.Generator().manual_seed(seed)

    def mine(self, values: torch.Tensor) -> torch.Tensor:
        """This worker's rows of a whole batch's ``values`` (dim 0; rank r takes the r-th equal part)."""
        part = self.share(len(values), "batch of draws")
        return values[self.rank * part : (self.rank + 1) * part]

    def total(self, value: torch.Tensor) -> torch.Tensor:
        """The workers' sum of a (detached) tensor, e.g. a loss's denominator over the whole batch."""
        return self.mean(value) * self.size

    def average_gradients(self, params: Iterable[nn.Parameter]) -> None:
        """Replace every worker's gradients by their mean over the workers (in place). The workers run
        the same code on batches of one shape, so the same parameters have gradients in every one."""
        if self.size == 1:
            return
        import torch.distributed as dist

        grads = [p.grad for p in params if p.grad is not None]
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        flat /= self.size
        offset = 0
        for grad in grads:
            grad.copy_(flat[offset : offset + grad.numel()].view_as(grad))
            offset += grad.numel()

    def mean(self, values: torch.Tensor) -> torch.Tensor:
        """The workers' mean of a (detached) tensor, e.g. the step's losses for the log."""
        if self.size == 1:
            return values
        import torch.distributed as dist

        values = values.detach().clone()
        dist.all_reduce(values)
        return values / self.size

    def start_in_sync(self, module: nn.Module) -> None:
        """Every worker takes rank 0's weights (they are built alike; this makes it certain)."""
        if self.size == 1:
            return
        import torch.distributed as dist

        with torch.no_grad():
            for tensor in module.state_dict().values():
                dist.broadcast(tensor, 0)

    def check_in_sync(self, module: nn.Module) -> None:
        """Raise unless every worker's weights equal rank 0's bit for bit."""
        if self.size == 1:
            return
        import torch.distributed as dist

        mine = torch.cat([t.detach().reshape(-1).double() for t in module.state_dict().values()])
        lead = mine.clone()
        dist.broadcast(lead, 0)
        differs = torch.tensor([float(not torch.equal(mine, lead))])
        dist.all_reduce(differs)
        if differs.item():
            raise VlaSteerError(
                f"data-parallel workers' weights diverged ({int(differs.item())} of {self.size} differ from rank 0's)"
            )


def run_team(worker: Callable[..., Any], size: int, *args: Any) -> None:
    """``worker(team, *args)`` in ``size`` spawned processes, one torch thread each, joined on return.

    A worker's exception is raised here (torch.multiprocessing's ProcessRaisedException, with the
    worker's traceback)."""
    if size < 1:
        raise VlaSteerError(f"workers must be 1 or more, got {size}")
    import torch.multiprocessing as mp

    with tempfile.TemporaryDirectory(prefix="vla-steer-team-") as rendezvous:
        mp.spawn(_enter_team, args=(size, str(Path(rendezvous) / "store"), worker, args), nprocs=size, join=True)


def _enter_team(rank: int, size: int, store: str, worker: Callable[..., Any], args: tuple) -> None:
    import torch.distributed as dist

    set_torch_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=size)
    try:
        worker(Team(rank, size), *args)
        dist.barrier()
    finally:
        dist.destroy_process_group()
    # Done: leave without the interpreter's teardown, where a C++ static destructor can meet a gloo
    # thread still winding down and abort the process (SIGABRT) after its work was finished.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
