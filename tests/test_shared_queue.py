"""Workers that draw from one shared queue (vla_steer.shared_queue): every item comes back once, from
several workers; a worker's exception is raised in the caller with the worker's traceback; a worker
killed mid-run loses nothing and repeats nothing."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import psutil
import pytest

from vla_steer.executors import LocalExecutor
from vla_steer.shared_queue import ExecutorError


@pytest.fixture(autouse=True)
def importable_here(monkeypatch):
    """The workers unpickle this module's functions by name (tests.test_shared_queue): put the
    repository root on the path they are given (pytest's importlib mode leaves it off)."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1]))


def _square_slowly(drawn):
    """Yields each drawn item's square with the worker's pid, a little later (so both workers draw)."""
    for index, item in drawn:
        time.sleep(0.05)
        yield index, (item * item, os.getpid())


def _fail_on_three(drawn):
    for index, item in drawn:
        if item == 3:
            raise ValueError(f"item {item} is bad")
        yield index, item


class _Unsendable(Exception):
    def __init__(self):
        super().__init__("holds a lambda")
        self.callback = lambda: None  # no pickle can carry it to the caller


def _raise_unsendable(drawn):
    for _ in drawn:
        raise _Unsendable()
    yield  # pragma: no cover


def _die_at_once(drawn):
    os._exit(3)
    yield from drawn  # pragma: no cover


def _workers_of_this_run() -> list[psutil.Process]:
    """The processes forked for this test session's runs: children of the fork server."""
    servers = [p for p in psutil.Process().children() if "forkserver" in " ".join(p.cmdline())]
    return [child for server in servers for child in server.children()]


def test_every_item_comes_back_once_from_workers_sharing_one_queue():
    results = list(LocalExecutor(2).stream(print, ("worker up",), _square_slowly, range(12)))
    assert sorted(square for square, _ in results) == [i * i for i in range(12)]
    assert len({pid for _, pid in results}) == 2, "one worker drew every item"
    assert os.getpid() not in {pid for _, pid in results}


def test_one_worker_runs_in_this_process():
    results = list(LocalExecutor(1).stream(print, ("in process",), _square_slowly, range(3)))
    assert results == [(0, os.getpid()), (1, os.getpid()), (4, os.getpid())]


def test_a_workers_exception_is_raised_here_with_its_traceback():
    with pytest.raises(ValueError, match="item 3 is bad") as raised:
        list(LocalExecutor(2).stream(print, ("worker up",), _fail_on_three, range(6)))
    notes = "\n".join(getattr(raised.value, "__notes__", []))
    assert "raised in worker process" in notes and "_fail_on_three" in notes


def test_an_exception_that_cannot_be_sent_comes_back_as_its_traceback():
    with pytest.raises(ExecutorError, match="holds a lambda") as raised:
        list(LocalExecutor(2).stream(print, ("worker up",), _raise_unsendable, range(4)))
    assert "_raise_unsendable" in str(raised.value)


def test_workers_that_die_before_drawing_are_an_error_not_a_hang():
    with pytest.raises(ExecutorError, match="died before it drew"):
        list(LocalExecutor(2).stream(print, ("worker up",), _die_at_once, range(4)))


def test_a_worker_killed_mid_run_loses_nothing():
    results, killed = [], None
    for result in LocalExecutor(2).stream(print, ("worker up",), _square_slowly, range(40)):
        results.append(result)
        if killed is None:
            workers = _workers_of_this_run()
            assert workers, "no worker process found to kill"
            killed = workers[0].pid
            os.kill(killed, signal.SIGKILL)
    squares = sorted(square for square, _ in results)
    assert killed is not None and squares == [i * i for i in range(40)]
    assert any(pid != killed for _, pid in results)
