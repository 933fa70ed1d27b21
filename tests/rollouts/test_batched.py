"""Lockstep batched rollouts: an episode's actions and outcome are the same alone or in a
batch of 16 with other tasks and conditions, and steering a batch is steering each episode alone.

Exact mode is bitwise the one-episode loop. The default mode (one batched call per step) agrees up
to the image encoders' float summation order: an episode may leave the alone trajectory only at an
action-bin near-tie (its first differing action is one bin away), never by a row mix-up."""

from __future__ import annotations

import json
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import pytest
import torch

from interp.hooks import Site, add_vector, override_neurons, row_scoped
from interp.models import checkpoint_path
from rollouts.batched import EnvPool, EpisodeRequest, LockstepRunner, run_lockstep
from rollouts.episode import RandomPolicy, make_env, run_episode
from rollouts.experts import ExpertPolicy
from rollouts.runner import EvalConfig, Workers, evaluate, read_episodes

STEPS = 5
KEYS = (("open_drawer", ""), ("stove_on", "slowly"), ("bowl_on_plate", "high"), ("close_drawer", ""))
CONDITIONS = (None, "neurons", "vector", "prefill")


@pytest.fixture(scope="module")
def adapter():
    from interp.adapters.inspect import load_adapter

    return load_adapter(checkpoint_path())


def _intervention(adapter):
    def make(condition):
        if condition == "neurons":
            return override_neurons(adapter, {1: [3, 5, 7, 11], 2: [40, 41]}, 6.0)
        if condition == "vector":
            return add_vector(adapter, Site("resid", 2), torch.linspace(-4, 4, adapter.d_model))
        if condition == "prefill":
            return add_vector(
                adapter, Site("resid", 1), torch.ones(adapter.d_model) * 3.0, positions="instruction", phase="prefill"
            )
        return nullcontext()

    return row_scoped(adapter, make)


def _make_env(adapter):
    return lambda key: make_env("tabletop", key[0], key[1], adapter.image_size, STEPS)


@pytest.fixture(scope="module")
def requests():
    """16 episodes: every task x condition, seeds shared across conditions (paired)."""
    return [EpisodeRequest(40 + i % 4, KEYS[i % 4], condition=CONDITIONS[i // 4], tag=i) for i in range(16)]


@pytest.fixture(scope="module")
def alone(adapter, requests):
    """Each episode by the one-episode loop, under its condition's intervention."""
    out = {}
    for request in requests:
        env = _make_env(adapter)(request.env_key)
        try:
            with _intervention(adapter)(request.condition):
                out[request.tag] = run_episode(adapter, env, request.seed, env.instruction)
        finally:
            env.close()
    return out


def test_exact_mode_is_the_one_episode_loop_bit_for_bit(adapter, requests, alone):
    finished = run_lockstep(
        adapter, requests, _make_env(adapter), batch=16, exact=True, intervention=_intervention(adapter)
    )
    assert sorted(f.request.tag for f in finished) == list(range(16))
    for f in finished:
        assert f.record == alone[f.request.tag], f.request
    unsteered = {r.seed: alone[r.tag]["actions"] for r in requests if r.condition is None}
    for condition in CONDITIONS[1:]:  # each intervention changes what the robot does
        assert any(alone[r.tag]["actions"] != unsteered[r.seed] for r in requests if r.condition == condition)


def test_default_mode_one_call_per_step_leaves_alone_only_at_a_near_tie(adapter, requests, alone):
    pool = EnvPool(_make_env(adapter), threads=1)  # an env thread: two lanes, whatever the machine's cores
    runner = LockstepRunner(adapter, batch=16, intervention=_intervention(adapter), pool=pool)
    with runner:
        finished = list(runner.run(requests))
    pool.close()
    # two lanes of 8 take turns (one acts while the other's envs step): one batched call per lane and step
    assert runner.batched and runner.lanes == 2 and runner.stats.policy_calls == 2 * STEPS
    identical = 0
    for f in finished:
        mine, ref = f.record, alone[f.request.tag]
        if mine == ref:
            identical += 1
            continue
        first = next(t for t, (a, b) in enumerate(zip(mine["actions"], ref["actions"])) if a != b)
        bins = adapter.action_tokens(np.array([mine["actions"][first], ref["actions"][first]]))
        assert np.abs(bins[0] - bins[1]).max() <= 1, (f.request, first)  # a near-tie, not a row mix-up
    assert identical >= 12, identical


def test_rows_drop_out_and_are_refilled_without_changing_the_others(adapter):
    """Batch 3 over 7 episodes whose step limits differ: rows finish at different steps and new
    episodes start in their place; every record is still the one-episode loop's (exact mode)."""
    limits = {"a": 2, "b": 4, "c": 3}
    make = lambda key: make_env("tabletop", "stove_off", "", adapter.image_size, limits[key])  # noqa: E731
    requests = [EpisodeRequest(70 + i, "abc"[i % 3], tag=i) for i in range(7)]
    runner = LockstepRunner(adapter, make, batch=3, exact=True)
    with runner:
        finished = list(runner.run(requests))
    assert [f.request.tag for f in finished][:4] == [0, 2, 1, 3]  # in the order their limits end
    for f in finished:
        env = make(f.request.env_key)
        try:
            assert f.record == run_episode(adapter, env, f.request.seed, env.instruction)
        finally:
            env.close()
    assert len(runner.pool.all) <= 4  # envs are reused, not one per episode


class ExplodingPolicy(RandomPolicy):
    def act(self, observation, instruction):
        if self.rng.random() < 0.3:
            raise RuntimeError("policy exploded")
        return super().act(observation, instruction)


@pytest.mark.parametrize(
    "policy", [RandomPolicy(3), ExpertPolicy(image_size=32), ExplodingPolicy(5)], ids=["random", "expert", "crashing"]
)
def test_evaluate_batched_writes_the_same_episodes(tmp_path, policy):
    config = EvalConfig("stove_on", episodes=5, seed=11, max_steps=40, image_size=32, gifs=1)
    one = evaluate(policy, config, tmp_path / "one", quiet=True)
    four = evaluate(policy, config, tmp_path / "four", quiet=True, batch=4)

    def by_episode(run):  # a traceback names the frames it passed through: the loops differ there
        episodes = sorted(read_episodes(tmp_path / run), key=lambda e: e["episode"])
        tracebacks = [e.pop("traceback", None) for e in episodes]
        assert all(t is None or "policy exploded" in t for t in tracebacks)
        return episodes, [t is None for t in tracebacks]

    assert by_episode("four") == by_episode("one")
    assert json.dumps(four, sort_keys=True) == json.dumps(one, sort_keys=True)
    assert (tmp_path / "four" / "gifs" / "episode_000.gif").exists()


def _expert_setup():
    """A worker's policy for the evaluations below (rollouts.runner.Workers)."""
    return ExpertPolicy(image_size=32), None


def test_evaluate_in_workers_writes_the_episodes_of_this_process(tmp_path, monkeypatch):
    """Two worker processes drawing from one queue (batches of 3 each) write the records and summary
    of the batched run in this process, and a rerun adds nothing to them."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[2]))  # the workers import _expert_setup
    config = EvalConfig("stove_on", episodes=7, seed=21, max_steps=40, image_size=32, gifs=1)
    here = evaluate(ExpertPolicy(image_size=32), config, tmp_path / "here", quiet=True, batch=3)
    workers = Workers(2, _expert_setup)
    there = evaluate(ExpertPolicy(image_size=32), config, tmp_path / "workers", quiet=True, batch=3, workers=workers)
    by_episode = lambda run: sorted(read_episodes(tmp_path / run), key=lambda e: e["episode"])  # noqa: E731
    assert by_episode("workers") == by_episode("here") and len(by_episode("here")) == 7
    assert json.dumps(there, sort_keys=True) == json.dumps(here, sort_keys=True)
    assert (tmp_path / "workers" / "gifs" / "episode_000.gif").exists()
    again = evaluate(ExpertPolicy(image_size=32), config, tmp_path / "workers", quiet=True, batch=3, workers=workers)
    assert again == there and len(by_episode("workers")) == 7
    # --batch 1 in workers: each runs the one-episode loop's episodes, one row at a time
    alone = evaluate(ExpertPolicy(image_size=32), config, tmp_path / "alone", quiet=True)
    ones = evaluate(ExpertPolicy(image_size=32), config, tmp_path / "ones", quiet=True, batch=1, workers=workers)
    assert by_episode("ones") == by_episode("alone") and ones == alone


def test_a_steered_evaluate_in_workers_is_the_one_process_run(tmp_path, cli):
    """`vla-steer evaluate --steer` in two workers writes the episodes one process writes."""
    preset = Path(__file__).resolve().parents[2] / "steering" / "presets" / "tiny-vla-default" / "faster.yaml"
    args = ["evaluate", "--model", "tiny-vla-default", "--task", "stove_on", "--episodes", 6, "--max-steps", 12]
    args += ["--seed", 3, "--batch", 2, "--steer", preset, "--quiet", "--out"]
    for workers in (1, 2):
        assert cli(*args, tmp_path / f"w{workers}", "--workers", workers).code == 0
    records = {w: sorted(read_episodes(tmp_path / f"w{w}"), key=lambda e: e["episode"]) for w in (1, 2)}
    assert records[1] == records[2] and len(records[1]) == 6
    unsteered = tmp_path / "unsteered"
    assert cli(*args[:-4], "--quiet", "--out", unsteered).code == 0
    plain = sorted(read_episodes(unsteered), key=lambda e: e["episode"])
    assert [e["actions"] for e in plain] != [e["actions"] for e in records[2]]  # the preset acted


def test_experiment_batches_compose_with_workers(tmp_path):
    """workers x batch: 2 spawned workers, each running lockstep batches of 3, write the records a
    one-episode run writes (the scripted expert: no model to load)."""
    from steering.experiment.run import run_experiment
    from steering.experiment.validation import parse_spec

    spec = parse_spec(
        {
            "name": "b",
            "model": "expert",
            "tasks": ["stove_on", "close_drawer"],
            "episodes": 4,
            "seed": 2,
            "max_steps": 30,
            "image_size": 32,
            "gifs": 1,
            "conditions": [{"name": "unsteered", "type": "unsteered"}],
        }
    )
    run_experiment(spec, tmp_path / "one", workers=1, quiet=True)
    run_experiment(spec, tmp_path / "batched", workers=2, quiet=True, batch=3)
    run_experiment(spec, tmp_path / "inproc", workers=1, quiet=True, batch=3)
    key = lambda e: (e["condition"], e["task"], e["episode"])  # noqa: E731
    reference = sorted(read_episodes(tmp_path / "one"), key=key)
    assert len(reference) == 8
    for run in ("batched", "inproc"):
        assert sorted(read_episodes(tmp_path / run), key=key) == reference
        assert json.loads((tmp_path / run / "summary.json").read_text()) == json.loads(
            (tmp_path / "one" / "summary.json").read_text()
        )


def test_experiment_conditions_in_one_batch_equal_each_alone(tmp_path, adapter):
    """A spec's vector condition and unsteered in one lockstep batch (exact mode) give the records
    of the one-episode path, condition by condition."""
    from steering.experiment.run import run_experiment
    from steering.experiment.validation import parse_spec
    from steering.vectors import ConceptVectors, MethodVectors, save_vectors

    direction = np.random.default_rng(0).normal(size=adapter.d_model).astype(np.float32)
    save_vectors(
        ConceptVectors("open", 2, {"residual": MethodVectors(direction, "residual")}), tmp_path / "open.safetensors"
    )
    raw = {
        "name": "mixed",
        "model": str(checkpoint_path()),
        "tasks": ["stove_on", "open_drawer"],
        "episodes": 2,
        "seed": 5,
        "max_steps": 4,
        "image_size": 64,
        "gifs": 0,
        "conditions": [
            {"name": "unsteered", "type": "unsteered"},
            {
                "name": "open_vector",
                "type": "vector",
                "vectors": str(tmp_path / "open.safetensors"),
                "method": "residual",
                "alpha": [4.0],
                "layer": 2,
            },
        ],
    }
    spec = parse_spec(raw, tmp_path / "spec.yaml")
    run_experiment(spec, tmp_path / "one", quiet=True)
    run_experiment(spec, tmp_path / "batch", quiet=True, batch=8, exact=True)
    key = lambda e: (e["condition"], e["task"], e["episode"])  # noqa: E731
    one, batch = (sorted(read_episodes(tmp_path / d), key=key) for d in ("one", "batch"))
    assert len(one) == 8 and batch == one
    assert {e["condition"] for e in one} == {"unsteered", "open_vector@alpha=4.0"}


def test_cli_batch_option(tmp_path):
    from typer.testing import CliRunner

    from steering.cli import app

    result = CliRunner().invoke(
        app,
        [
            "evaluate",
            "--model",
            "random",
            "--task",
            "stove_off",
            "--episodes",
            "3",
            "--max-steps",
            "6",
            "--batch",
            "2",
            "--out",
            str(tmp_path / "run"),
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    assert sorted(e["episode"] for e in read_episodes(tmp_path / "run")) == [0, 1, 2]


def test_cli_threads_option_sets_the_processs_torch_threads(tmp_path):
    """`evaluate --threads 1` (for several evaluate processes on one machine) takes effect in the process."""
    import torch
    from typer.testing import CliRunner

    from steering.cli import app

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        result = CliRunner().invoke(
            app,
            [
                "evaluate",
                "--model",
                "random",
                "--task",
                "stove_on",
                "--episodes",
                "1",
                "--max-steps",
                "3",
                "--threads",
                "1",
                "--out",
                str(tmp_path / "run"),
                "--quiet",
            ],
        )
        assert result.exit_code == 0, result.output
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
