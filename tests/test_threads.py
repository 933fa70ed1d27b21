"""vla_steer.threads: what 'auto' resolves to, torch's count set and restored, and the training
settings (a fixed count, OpenMP's and MKL's dynamic adjustment off) restored on exit."""

import os

import pytest
import torch

from rollouts.batched import SMALL_WEIGHTS_BYTES, default_workers, env_threads, policy_threads
from vla_steer.errors import VlaSteerError
from vla_steer.threads import (
    auto_threads,
    cpu_settings,
    resolve_threads,
    set_dynamic_threads,
    set_torch_threads,
    threading_libraries,
    torch_threads,
)


def test_thread_settings_are_fixed_while_training_and_restored_after(monkeypatch):
    """cpu_settings resolves 'auto' to a number, pins it, turns OpenMP's load-based thread
    adjustment (OMP_DYNAMIC) and MKL's dynamic mode off, and restores all of it on exit."""
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert auto_threads() == 3
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert auto_threads() == len(os.sched_getaffinity(0))
    omp, _ = threading_libraries()
    before_threads, before_dynamic = torch.get_num_threads(), set_dynamic_threads(True)
    try:
        with cpu_settings(0) as count:
            assert count == auto_threads() == torch.get_num_threads()
            if omp is not None:
                assert omp.omp_get_dynamic() == 0
        assert torch.get_num_threads() == before_threads
        if omp is not None:
            assert omp.omp_get_dynamic() == 1
        with cpu_settings(1) as count:
            assert count == torch.get_num_threads() == 1
    finally:
        set_dynamic_threads(*before_dynamic)
        torch.set_num_threads(before_threads)


def test_torch_threads_are_set_and_restored(monkeypatch):
    before = torch.get_num_threads()
    try:
        with torch_threads(1) as count:
            assert count == torch.get_num_threads() == 1
        assert torch.get_num_threads() == before
        monkeypatch.setenv("OMP_NUM_THREADS", "2")
        assert set_torch_threads(0) is True and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_a_negative_count_is_refused():
    assert resolve_threads(4) == 4
    with pytest.raises(VlaSteerError, match="positive count or 0"):
        resolve_threads(-1)


def test_a_batched_cpu_run_gets_a_worker_per_core_that_fills_a_batch(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    assert default_workers(episodes=64, batch=16) == 4  # four cores, four batches' worth
    assert default_workers(episodes=20, batch=16) == 2  # a second worker still has rows to fill
    assert default_workers(episodes=64, batch=1) == 1  # the one-episode loop is one process
    assert default_workers(episodes=64, batch=16, device="cuda") == 1
    assert default_workers(episodes=64, batch=16, weights_bytes=SMALL_WEIGHTS_BYTES + 1) == 1
    monkeypatch.setenv("OMP_NUM_THREADS", "32")
    assert default_workers(episodes=1000, batch=16) == 8  # a copy of the model per worker: at most eight
    # a worker's threads come from its share of the cores, not the machine's
    assert env_threads(1) == 8 and policy_threads(1) == 24
    assert env_threads(8) == 2 and policy_threads(8) == 2
    assert env_threads(16) == 0 and policy_threads(16) == 2
