"""Executors: the same spec and seed give identical episodes locally and on Ray, and a worker
killed mid-episode has its episode rerun elsewhere with nothing finished repeated."""

import json
import os
import signal
from pathlib import Path

import psutil
import pytest

from steering.experiment.run import _init_worker, _run_job, jobs_for, run_experiment
from steering.experiment.validation import parse_spec
from vla_steer.errors import UnknownNameError
from vla_steer.executors import LocalExecutor, RayExecutor, make_executor

SPEC = {
    "name": "exec",
    "model": "random",
    "tasks": ["stove_on", "open_drawer"],
    "episodes": 3,
    "seed": 5,
    "max_steps": 40,
    "gifs": 0,
    "image_size": 32,
    "conditions": [{"name": "unsteered", "type": "unsteered"}],
}


def episodes_by_key(run_dir):
    out = {}
    for line in (run_dir / "episodes.jsonl").read_text().splitlines():
        e = json.loads(line)
        key = (e["condition"], e["task"], e["episode"])
        assert key not in out, f"episode {key} recorded twice"
        out[key] = (e["actions"], e["eef_positions"], e["success"])
    return out


def test_local_pool_and_ray_give_identical_episodes(tmp_path, ray_session):
    spec = parse_spec(SPEC)
    run_experiment(spec, tmp_path / "local", workers=2, quiet=True)
    run_experiment(spec, tmp_path / "ray", workers=2, quiet=True, executor="ray")
    local, on_ray = episodes_by_key(tmp_path / "local"), episodes_by_key(tmp_path / "ray")
    assert len(local) == 6 and local == on_ray


def _kill_one(processes):
    victim = processes[0]
    os.kill(victim.pid, signal.SIGKILL)
    return victim.pid


def _ray_workers():
    return [p for p in psutil.process_iter(["cmdline"]) if "_RayWorker" in " ".join(p.info["cmdline"] or [])]


def _pool_workers():
    return [p for p in psutil.Process().children(recursive=True) if "spawn_main" in _cmdline(p)]


def _cmdline(process: psutil.Process) -> str:
    """A child's command line; "" for one that exited meanwhile (gone, or a zombie not yet reaped)."""
    try:
        return " ".join(process.cmdline())
    except (psutil.NoSuchProcess, psutil.ZombieProcess):
        return ""


@pytest.mark.parametrize("executor", ["local", "ray"])
def test_a_worker_killed_mid_run_loses_nothing(executor, request):
    if executor == "ray":
        request.getfixturevalue("ray_session")
    spec = parse_spec({**SPEC, "episodes": 4, "max_steps": 60})
    jobs = jobs_for(spec)
    runner = LocalExecutor(2) if executor == "local" else RayExecutor(2)
    results, killed = [], None
    for record in runner.map_unordered(_init_worker, (spec,), _run_job, jobs):
        results.append(record)
        if killed is None:
            workers = _pool_workers() if executor == "local" else _ray_workers()
            assert workers, "no worker process found to kill"
            killed = _kill_one(workers)
    keys = [(r["task"], r["episode"]) for r in results]
    assert killed is not None and sorted(keys) == sorted((j.task, j.episode) for j in jobs)
    assert len(set(keys)) == len(keys)
    # The rerun episode is the same episode: compare with a fresh in-process run of every job.
    expected = {
        (r["task"], r["episode"]): r["actions"]
        for r in LocalExecutor(1).map_unordered(_init_worker, (spec,), _run_job, jobs)
    }
    assert {(r["task"], r["episode"]): r["actions"] for r in results} == expected


def test_unknown_executor_lists_the_valid_ones():
    with pytest.raises(UnknownNameError, match="local, ray"):
        make_executor("dask")


def _sleep_and_report(path: str) -> None:
    import time

    with open(path, "a") as f:
        f.write(f"{os.getpid()}\n")
    time.sleep(120)


def _sleep_and_report_drawn(drawn):
    for _, path in drawn:
        _sleep_and_report(path)
        yield


@pytest.mark.parametrize("how", ["map_unordered", "stream"])
def test_pool_workers_die_with_a_killed_parent(tmp_path, how):
    """A run killed from outside must not leave its workers computing (and writing) behind it,
    whether spawned by the pool or forked from the shared queue's server."""
    import subprocess
    import sys
    import time

    pids = tmp_path / "pids.txt"
    script = (
        "import sys; sys.path[:0] = [{root!r}, {tests!r}]\n"
        "from vla_steer.executors import LocalExecutor\n"
        "from test_executors import _sleep_and_report, _sleep_and_report_drawn\n"
        "if __name__ == '__main__':\n"
        "    call = {call}\n"
        "    list(call(print, ('worker up',), {fn}, [{p!r}, {p!r}]))\n"
    ).format(
        root=str(Path(__file__).parents[2]),
        tests=str(Path(__file__).parent),
        p=str(pids),
        call=f"LocalExecutor(2).{how}",
        fn="_sleep_and_report" if how == "map_unordered" else "_sleep_and_report_drawn",
    )
    parent = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.time() + 60
    while time.time() < deadline and (not pids.exists() or len(pids.read_text().split()) < 2):
        time.sleep(0.2)
    workers = [int(x) for x in pids.read_text().split()]
    assert len(workers) == 2
    parent.kill()
    parent.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(
        psutil.pid_exists(p) and psutil.Process(p).status() != "zombie" for p in workers
    ):
        time.sleep(0.2)
    alive = [p for p in workers if psutil.pid_exists(p) and psutil.Process(p).status() != "zombie"]
    for p in alive:
        os.kill(p, signal.SIGKILL)
    assert not alive, f"workers {alive} outlived their killed parent"
