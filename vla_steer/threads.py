"""How many CPU threads a process computes with: torch's intra-op count, and OpenMP's and MKL's
dynamic adjustment of it. Every place that sets threads goes through here.

torch is imported inside the functions (and is optional for :func:`set_torch_threads`), so this
module imports nothing heavy and works where torch is not installed.
"""

from __future__ import annotations

import ctypes
import functools
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from vla_steer.errors import VlaSteerError


def auto_threads() -> int:
    """What a thread count of 0 ("auto") means: ``OMP_NUM_THREADS`` when it is a positive integer,
    else the number of CPUs this process may run on (torch's own default). A property of the
    machine and its settings, never of its load, so it is the same at every start on the same machine."""
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def resolve_threads(threads: int) -> int:
    """A concrete thread count: ``threads`` itself, or :func:`auto_threads` for 0."""
    if threads < 0:
        raise VlaSteerError(f"threads must be a positive count or 0 (auto), got {threads}")
    return int(threads) or auto_threads()


def set_torch_threads(count: int) -> bool:
    """Set torch's intra-op thread count (0: :func:`auto_threads`); False, and nothing set, where
    torch is not installed (a worker process that only renders, say)."""
    try:
        import torch
    except ImportError:
        return False
    torch.set_num_threads(resolve_threads(count))
    return True


@contextmanager
def torch_threads(count: int) -> Iterator[int]:
    """torch's intra-op thread count set for the body (0: :func:`auto_threads`), restored after; yields it."""
    import torch

    before = torch.get_num_threads()
    resolved = resolve_threads(count)
    torch.set_num_threads(resolved)
    try:
        yield resolved
    finally:
        torch.set_num_threads(before)


@contextmanager
def cpu_settings(threads: int) -> Iterator[int]:
    """Fix the thread count for the body (0: :func:`auto_threads`) and yield it; flush denormals
    (tiny gradients otherwise slow CPU matmuls down by an order of magnitude).

    A fixed count is not enough on its own: with ``OMP_DYNAMIC=true`` libgomp gives a parallel
    region fewer threads as the load average rises, and MKL's dynamic mode (on by default) may
    use fewer than asked; either changes how reductions are split, hence the bits. Intel's
    reproducibility conditions ask for both off, so they are off in the body and restored after.

    The price of a fixed count on a busy machine: OpenMP threads spin-wait for a descheduled peer.
    ``OMP_WAIT_POLICY=PASSIVE`` in the environment (read when torch loads) makes them sleep instead,
    without changing the numbers; one thread avoids the wait altogether.
    """
    import torch

    count = resolve_threads(threads)
    old_threads, old_flush = torch.get_num_threads(), torch.set_flush_denormal(True)
    old_dynamic = set_dynamic_threads(False)
    torch.set_num_threads(count)
    try:
        yield count
    finally:
        torch.set_num_threads(old_threads)
        set_dynamic_threads(*old_dynamic)
        torch.set_flush_denormal(False) if not old_flush else None


@functools.lru_cache(maxsize=1)
def threading_libraries() -> tuple[Any, Any]:
    """The OpenMP runtime and the MKL that torch runs on, as ctypes handles (None where absent)."""
    import torch

    lib = Path(torch.__file__).parent / "lib"
    found: list[Any] = []
    for names, symbol in (
        (sorted(lib.glob("libgomp*.so*")) + sorted(lib.glob("libiomp*.so*")), "omp_set_dynamic"),
        ([lib / "libtorch_cpu.so"], "MKL_Set_Dynamic"),
    ):  # C API (mkl_set_dynamic: Fortran's)
        handle = None
        for candidate in [*names, None]:  # None: symbols already global in the process
            try:
                loaded = ctypes.CDLL(str(candidate) if candidate else None)
            except OSError:
                continue
            if hasattr(loaded, symbol):
                handle = loaded
                break
        found.append(handle)
    return found[0], found[1]


def set_dynamic_threads(omp: bool, mkl: bool | None = None) -> tuple[bool, bool]:
    """Set OpenMP's and MKL's dynamic thread adjustment (``mkl`` None: as ``omp``); return the
    previous settings (MKL's from ``MKL_DYNAMIC``, default on: MKL has no getter)."""
    omp_lib, mkl_lib = threading_libraries()
    old_omp = bool(omp_lib.omp_get_dynamic()) if omp_lib is not None else False
    old_mkl = os.environ.get("MKL_DYNAMIC", "true").strip().lower() not in ("false", "0", "no")
    if omp_lib is not None:
        omp_lib.omp_set_dynamic(ctypes.c_int(int(omp)))
    if mkl_lib is not None:
        mkl_lib.MKL_Set_Dynamic(ctypes.c_int(int(omp if mkl is None else mkl)))
    return old_omp, old_mkl
