"""Closed-loop episodes per second: lockstep batches of B episodes against the one-episode loop.

Baseline (named): the current one-episode loop (``rollouts.episode.run_episode`` over the same
episodes, one env per task reused, as ``evaluate`` and an experiment worker run them). Measured:
``rollouts.batched.LockstepRunner`` at each B (default mode: one batched policy call per control
step), on the same seeds, tasks and step limit, in the same process, after a warm-up. Per mode:
episodes per second and its ratio to the baseline (wall clock, and CPU time of this process, which
a machine shared with other jobs distorts far less), the time split between the policy and the env
(physics + rendering both cameras), and the identity rate: the share of episodes whose record is
bitwise the baseline's (the default mode agrees up to float summation order, see
rollouts.batched). ``--exact B`` adds the exact mode at that B (identity must be 100 %).
``--one-token-per-pass`` adds the baseline with the tiny VLA's speculative decoding turned off (a
no-op hook on the decoder; every action is the prefill and six single-token passes, as under any
steering hook): its ratio is what speculation gains, its identity rate how often it changes a record.

``--two-cores B`` adds the machine's second core, two ways: the one-episode loop with 2 torch threads
(what a second core gives the baseline), and two worker processes of 1 thread each, each running a
lockstep batch of B over half the episodes (``experiment run --workers 2 --batch B``'s composition;
the wall clock spans both, from work handed out to the last record back, workers started and warmed
up before).

``--latency`` adds the closed-loop action vs plain forward ratio (the budget: at most 2.0x), at batch 1
and at B = 16: one ``predict_actions`` (prefix, then the speculative decode of
``TinyVLA._decode_jacobi``: the prefix and six tokens guessed from the episode's previous action in
one pass, then short KV-cached passes until every token is settled; a batch decodes one token per
pass) against one teacher-forced forward of the same prefix + 7
action positions, and the same action decoded one token per pass (prefill + 6 single-token steps,
what a hooked decoder gets), interleaved medians over observations taken along closed-loop
episodes (the passes a speculative action needs depend on them; their mean is printed).
``--compile`` then measures again with the decoder's forward compiled by ``torch.compile``
(inductor, dynamic shapes; the toolkit itself never compiles; a replaced forward counts as a hook,
so that action is the one-token-per-pass decode), printing the compile time and the ratios against
the compiled and the eager forward.

Envs are built before the timed runs (enough per task for the largest B), so the ratios are
steady-state throughput; episodes cycle through four tasks. ``--rounds 2`` runs every mode twice,
in opposite orders (A B C .. C B A), and sums each mode's times, so a load that drifts during the
run biases no mode. Goal: >= 5x at B = 16 on 2 cores.

Run: ``python benchmarks/batched_rollouts.py [--episodes 32] [--max-steps 40] [--batches 1 4 16 32]
[--threads 1] [--rounds 2] [--exact 16] [--two-cores 16] [--one-token-per-pass] [--latency [--compile]]``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context

import torch

from interp.adapters.inspect import load_adapter
from interp.models import checkpoint_path
from rollouts.batched import EnvPool, EpisodeRequest, LockstepRunner
from rollouts.episode import make_env, run_episode

TASKS = (("open_drawer", ""), ("stove_on", ""), ("bowl_on_plate", ""), ("close_drawer", ""))


class TimedPolicy:
    """The adapter with its act() timed (the baseline's policy share); the episode protocol the runner
    looks for (``reset``, ``seed_episode``: a lerobot adapter's queue and flow noise) is the adapter's."""

    def __init__(self, adapter):
        self.adapter, self.seconds = adapter, 0.0
        for name in ("reset", "seed_episode"):
            if hasattr(adapter, name):
                setattr(self, name, getattr(adapter, name))

    def act(self, observation, instruction):
        start = time.perf_counter()
        try:
            return self.adapter.act(observation, instruction)
        finally:
            self.seconds += time.perf_counter() - start


def baseline(adapter, pool: EnvPool, requests: list[EpisodeRequest]) -> tuple[dict, dict]:
    policy, records = TimedPolicy(adapter), {}
    envs = {key: pool.acquire(key) for key in TASKS}
    start, cpu = time.perf_counter(), time.process_time()
    for request in requests:
        env = envs[request.env_key]
        records[request.tag] = run_episode(policy, env, request.seed, env.instruction)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    for key, env in envs.items():
        pool.release(key, env)
    return {"wall": wall, "cpu": cpu, "policy": policy.seconds, "env": wall - policy.seconds}, records


def lockstep(adapter, pool: EnvPool, requests: list[EpisodeRequest], batch: int, exact: bool) -> tuple[dict, dict]:
    created = len(pool.all)
    runner = LockstepRunner(adapter, batch=batch, exact=exact, pool=pool)
    start, cpu = time.perf_counter(), time.process_time()
    records = {f.request.tag: f.record for f in runner.run(requests)}
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    stats = runner.stats
    return {
        "wall": wall,
        "cpu": cpu,
        "policy": stats.policy_s,
        "env": stats.env_s,
        "calls": stats.policy_calls,
        "new_envs": len(pool.all) - created,
    }, records


def with_threads(threads: int, run):
    """``run()`` with torch using ``threads`` threads, restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return run()
    finally:
        torch.set_num_threads(before)


def one_token_per_pass(adapter, run):
    """``run()`` with a no-op forward hook on the decoder: any hook turns the tiny VLA's speculative
    decoding off, so every action is the prefill and six single-token passes (what steered runs get)."""
    handle = adapter.model.language_model.model.register_forward_hook(lambda module, args, output: None)
    try:
        return run()
    finally:
        handle.remove()


_WORKER: dict = {}


def _start_worker(model: str | None, max_steps: int, per_task: int) -> None:
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    adapter = load_adapter(model or checkpoint_path())
    _WORKER.update(adapter=adapter, pool=env_pool(adapter, max_steps, per_task))


def _worker_lockstep(requests: list[EpisodeRequest], batch: int) -> tuple[dict, dict]:
    with torch.inference_mode():
        return lockstep(_WORKER["adapter"], _WORKER["pool"], requests, batch, False)


def two_workers(executor: ProcessPoolExecutor, requests: list[EpisodeRequest], batch: int) -> tuple[dict, dict]:
    """Half the episodes (every other one, so both halves mix the tasks) to each of two workers."""
    start = time.perf_counter()
    futures = [executor.submit(_worker_lockstep, requests[half::2], batch) for half in (0, 1)]
    results = [future.result() for future in futures]
    wall = time.perf_counter() - start
    timing = {
        "wall": wall,
        "cpu": sum(t["cpu"] for t, _ in results),
        "calls": sum(t["calls"] for t, _ in results),
        "policy": sum(t["policy"] for t, _ in results) / 2,
        "env": sum(t["env"] for t, _ in results) / 2,
    }
    return timing, {tag: record for _, records in results for tag, record in records.items()}


def env_pool(adapter, max_steps: int, per_task: int) -> EnvPool:
    """Envs built before any timed run: ``per_task`` of each task."""
    pool = EnvPool(lambda key: make_env("tabletop", key[0], key[1], adapter.image_size, max_steps))
    for key in TASKS:
        for _ in range(per_task):
            pool.add(key, make_env("tabletop", key[0], key[1], adapter.image_size, max_steps))
    return pool


@dataclass
class Latency:
    """Medians (seconds) of one closed-loop action (speculative decoding), the same action decoded
    one token per pass (the loop), and the plain forward; the action's mean decoder passes."""

    act: float
    loop: float
    forward: float
    passes: float


def closed_loop_frames(adapter, batch: int, steps: int) -> list[tuple[list, list, torch.Tensor | None]]:
    """``steps`` batches of ``batch`` rows: row i's observations along its own closed-loop episode
    (task i mod 4, seed i), with the row's previous action tokens (the speculative decode's guess
    in a rollout: how many passes it needs depends on both; None at an episode's first step)."""
    model, rows = adapter.model, []
    for i in range(batch):
        task, style = TASKS[i % len(TASKS)]
        env = make_env("tabletop", task, style, adapter.image_size, steps)
        adapter.seed_episode(i)
        obs, frames, previous = env.reset(seed=i)[0], [], []
        for _ in range(steps):
            frames.append(obs)
            action = adapter.act(obs, env.instruction)
            previous.append(torch.as_tensor(model.action_to_ids(action[None])))
            obs = env.step(action)[0]
        rows.append((frames, env.instruction, [None] + previous[:-1]))
        env.close()
    return [
        (
            [frames[t] for frames, _, _ in rows],
            [instruction for _, instruction, _ in rows],
            None if t == 0 else torch.cat([guesses[t] for _, _, guesses in rows]),
        )
        for t in range(steps)
    ]


def latency(adapter, batch: int, repeats: int, steps: int = 24) -> Latency:
    """Interleaved medians over ``repeats`` calls cycling through closed-loop frames."""
    model = adapter.model
    frames = closed_loop_frames(adapter, batch, steps)
    passes: list[int] = []
    decoder_pass = model._decoder_pass

    def counted(*args, **kwargs):  # an instance attribute, not a hook (hooks turn speculation off)
        passes.append(1)
        return decoder_pass(*args, **kwargs)

    times: dict[str, list[float]] = {"act": [], "loop": [], "forward": []}
    with torch.inference_mode():
        for repeat in range(repeats + 5):
            observations, instructions, guess = frames[repeat % steps]
            images, states = model.prepare_images(observations), model.prepare_states(observations)
            ids, mask = model.prepare_instructions(instructions)
            action_ids = torch.as_tensor(model.action_to_ids(model.predict_actions(observations, instructions)))
            runs = {
                "act": lambda: model.predict_actions(observations, instructions, guess=guess),
                "loop": lambda: model.predict_actions(observations, instructions, speculate=False),
                "forward": lambda: model.action_logits(images, ids, mask, states, action_ids),
            }
            for name, run in runs.items():
                start = time.perf_counter()
                run()
                if repeat >= 5:  # the first rounds warm up
                    times[name].append(time.perf_counter() - start)
            if repeat >= 5:
                model._decoder_pass = counted
                model.predict_actions(observations, instructions, guess=guess)
                del model._decoder_pass
    return Latency(*(statistics.median(times[name]) for name in ("act", "loop", "forward")), len(passes) / repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=None, help="tiny VLA directory (default: the shipped checkpoint)")
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--max-steps", type=int, default=40)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16, 32])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=9000)
    parser.add_argument("--exact", type=int, default=None, help="also run the exact mode at this B")
    parser.add_argument(
        "--two-cores",
        type=int,
        default=None,
        metavar="B",
        help="also the baseline at 2 threads and 2 workers x lockstep B",
    )
    parser.add_argument("--latency", action="store_true", help="closed-loop action vs plain forward ratios")
    parser.add_argument(
        "--one-token-per-pass",
        action="store_true",
        help="also the baseline with speculative decoding off (a no-op hook on the decoder)",
    )
    parser.add_argument("--compile", action="store_true", help="with --latency: again with the decoder compiled")
    parser.add_argument("--rounds", type=int, default=1, help="passes over the modes, alternating their order")
    parser.add_argument("--repeats", type=int, default=50, help="latency repeats")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    adapter = load_adapter(args.model or checkpoint_path())
    per_task = math.ceil(max(args.batches + [args.exact or 1, args.two_cores or 1]) / len(TASKS)) + 2
    pool = env_pool(adapter, args.max_steps, per_task)
    requests = [EpisodeRequest(args.seed + i, TASKS[i % len(TASKS)], tag=i) for i in range(args.episodes)]
    modes = [("one-episode loop (baseline)", lambda: baseline(adapter, pool, requests))]
    if args.one_token_per_pass:
        modes.append(
            (
                "one-episode loop, 1 token/pass",
                lambda: one_token_per_pass(adapter, lambda: baseline(adapter, pool, requests)),
            )
        )
    modes += [(f"lockstep B={b}", lambda b=b: lockstep(adapter, pool, requests, b, False)) for b in args.batches]
    if args.exact:
        modes.append(
            (f"lockstep B={args.exact}, exact mode", lambda: lockstep(adapter, pool, requests, args.exact, True))
        )
    executor = None
    if args.two_cores:
        executor = ProcessPoolExecutor(
            2,
            mp_context=get_context("spawn"),
            initializer=_start_worker,
            initargs=(args.model, args.max_steps, per_task),
        )
        for future in [executor.submit(_worker_lockstep, requests[:2], 2) for _ in range(2)]:
            future.result()  # both workers up and warm before timing
        modes.append(
            ("one-episode loop, 2 torch threads", lambda: with_threads(2, lambda: baseline(adapter, pool, requests)))
        )
        modes.append(
            (f"2 workers x lockstep B={args.two_cores}", lambda: two_workers(executor, requests, args.two_cores))
        )
    totals: dict[str, dict] = {}
    first: dict[str, dict] = {}
    with torch.inference_mode():
        lockstep(adapter, pool, requests[:4], 4, False)  # warm-up: allocator, renderers, kernels
        for round_ in range(args.rounds):
            for name, run in modes if round_ % 2 == 0 else modes[::-1]:
                timing, records = run()
                print(f"  round {round_ + 1}: {name}: {timing['wall']:.1f} s wall", file=sys.stderr, flush=True)
                first.setdefault(name, records)
                total = totals.setdefault(name, {})
                for key, value in timing.items():
                    total[key] = total.get(key, 0) + value
    pool.close()
    if executor is not None:
        executor.shutdown()
    base, reference = totals[modes[0][0]], first[modes[0][0]]
    rows = [(name, totals[name], first[name]) for name, _ in modes]
    steps = sum(r["length"] for r in reference.values())
    print(
        f"torch {torch.__version__}, {args.threads} torch thread(s); {args.episodes} episodes over "
        f"{len(TASKS)} tasks, seeds {args.seed}..{args.seed + args.episodes - 1}, max {args.max_steps} steps "
        f"({steps} control steps in all); image size {adapter.image_size}"
    )
    print(
        f"{'mode':34s} {'episodes/s':>10s} {'ratio':>7s} {'CPU ratio':>9s} {'policy':>7s} {'env':>6s} {'calls':>6s} "
        f"{'identical':>10s}"
    )
    for name, timing, records in rows:
        eps = args.episodes * args.rounds / timing["wall"]
        same = sum(records[i] == reference[i] for i in reference)
        print(
            f"{name:34s} {eps:10.3f} {base['wall'] / timing['wall']:6.2f}x {base['cpu'] / timing['cpu']:8.2f}x "
            f"{timing['policy'] / timing['wall']:6.0%} "
            f"{timing['env'] / timing['wall']:6.0%} {timing.get('calls', steps * args.rounds) // args.rounds:6d} "
            f"{same:4d}/{len(reference):<4d}"
            + (f"  (+{timing['new_envs']} envs built while timed)" if timing.get("new_envs") else "")
        )
    if args.latency:
        eager = {}
        for batch in (1, 16):
            timing = eager[batch] = latency(adapter, batch, args.repeats)
            print(
                f"closed-loop action vs plain forward at B={batch}: {timing.act * 1e3:.2f} ms vs "
                f"{timing.forward * 1e3:.2f} ms = {timing.act / timing.forward:.2f}x (goal <= 2.0x); "
                f"{timing.passes:.2f} decoder passes per action; one token per pass (7 passes): "
                f"{timing.loop * 1e3:.2f} ms = {timing.loop / timing.forward:.2f}x"
            )
        if args.compile:
            compiled_latency(adapter, eager, args.repeats)


def compiled_latency(adapter, eager: dict[int, Latency], repeats: int) -> None:
    """The latency pair again with the decoder's forward compiled (first calls, i.e. compiling,
    untimed). A replaced ``forward`` counts as a hook, so the action decodes one token per pass."""
    decoder = adapter.model.language_model.model
    start = time.perf_counter()
    decoder.forward = torch.compile(decoder.forward, dynamic=True)
    try:
        for batch in (1, 16):
            timing = latency(adapter, batch, repeats)
            if batch == 1:
                print(
                    f"compiled (inductor, dynamic shapes): warm-up and measurement {time.perf_counter() - start:.0f} s"
                )
            print(
                f"compiled at B={batch}: action {timing.act * 1e3:.2f} ms ({timing.passes:.2f} passes) vs compiled "
                f"forward {timing.forward * 1e3:.2f} ms = {timing.act / timing.forward:.2f}x; vs the eager forward "
                f"{eager[batch].forward * 1e3:.2f} ms = {timing.act / eager[batch].forward:.2f}x"
            )
    finally:
        del decoder.forward


if __name__ == "__main__":
    main()
