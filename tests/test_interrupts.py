"""A Ctrl-C whose KeyboardInterrupt Python drops (raised inside a destructor) still stops long work."""

from __future__ import annotations

import gc
import os
import signal
import sys

import pytest

from vla_steer.interrupts import latched_interrupts, raise_if_interrupted


class _InterruptedWhileCollected:
    """Sends this process SIGINT from its destructor: the handler runs there, and Python reports the
    KeyboardInterrupt to sys.unraisablehook instead of raising it (as in a native-code callback)."""

    def __del__(self) -> None:
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(1000):  # backward jumps: the interpreter runs the pending handler here
            pass


@pytest.fixture(autouse=True)
def pythons_own_sigint_handler():
    """Each test starts where the CLI does, with Python's handler (a test or library run earlier in
    the session may have left SIGINT ignored or handled otherwise)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.fixture
def unraisable(monkeypatch) -> list:
    seen: list = []
    monkeypatch.setattr(sys, "unraisablehook", lambda info: seen.append(info.exc_type))
    return seen


def _swallow_an_interrupt() -> None:
    _InterruptedWhileCollected()
    gc.collect()


def test_without_the_latch_the_interrupt_is_lost(unraisable) -> None:
    _swallow_an_interrupt()  # returns normally: the Ctrl-C is gone
    assert unraisable == [KeyboardInterrupt]
    raise_if_interrupted()  # nothing latched, nothing raised


def test_with_the_latch_the_lost_interrupt_is_raised_at_the_next_check(unraisable) -> None:
    before = signal.getsignal(signal.SIGINT)
    with latched_interrupts():
        _swallow_an_interrupt()
        assert unraisable == [KeyboardInterrupt]
        with pytest.raises(KeyboardInterrupt):
            raise_if_interrupted()
    assert signal.getsignal(signal.SIGINT) is before
    raise_if_interrupted()  # closed: a later loop starts clean


def test_an_ignored_sigint_stays_ignored() -> None:
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with latched_interrupts():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


def test_writing_demos_stops_at_the_episode_after_a_lost_interrupt(tmp_path, unraisable) -> None:
    """The LIBERO writer checks between episodes: no file, no temporary, the episodes not drained."""
    from rollouts.datasets import write_demos

    from .test_datasets import ENV_ARGS, PROBLEM_INFO, make_episode

    made = []

    def episodes():
        for seed in range(10):
            made.append(seed)
            if seed == 1:
                _swallow_an_interrupt()
            yield make_episode(3, seed)

    with latched_interrupts(), pytest.raises(KeyboardInterrupt):
        write_demos(tmp_path / "demos.hdf5", episodes(), env_args=ENV_ARGS, problem_info=PROBLEM_INFO)
    assert made == [0, 1] and unraisable == [KeyboardInterrupt]
    assert list(tmp_path.iterdir()) == []
