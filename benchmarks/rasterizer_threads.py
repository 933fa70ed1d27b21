"""Env steps with both cameras rendered, as the batched runner steps them: Mesa's software
rasterizer with its own helper threads against rendering on the calling thread.

Baseline (named): Mesa's default, one rasterizer thread per core (``LP_NUM_THREADS`` set to the
core count: ``rollouts.env`` sets 0 where it is unset), in the same run. Measured against it:
``LP_NUM_THREADS=0``, rendering on the calling thread; each with the envs stepped on one thread and
split over two (the envs of one thread step in turn; the threads run side by side, as an
``EnvPool``'s do). Each setting runs in a
process of its own, since Mesa reads the variable when it makes its first context. Figures are
milliseconds per env step (physics and both cameras), the mean over ``--steps`` rounds after 10
rounds of warm-up.

Run: ``python benchmarks/rasterizer_threads.py [--size 64] [--envs 8] [--steps 300]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from rollouts.env import TabletopEnv  # sets LP_NUM_THREADS only where unset: each child is given its own

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = {"Mesa default (baseline)": str(len(os.sched_getaffinity(0))), "LP_NUM_THREADS=0": "0"}


def measure(size: int, envs: int, threads: int, steps: int) -> float:
    """ms per env step: ``envs`` envs on each of ``threads`` threads, stepped round by round."""
    pools = [ThreadPoolExecutor(1) for _ in range(threads)]

    def make() -> TabletopEnv:
        env = TabletopEnv("stove_on", image_size=size)
        env.reset(seed=0)
        return env

    homes = [[pool.submit(make).result() for _ in range(envs)] for pool in pools]
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.2, 0.2, size=(steps + 10, 7))

    def step_all(index: int, round_: int) -> None:
        for env in homes[index]:
            env.step(actions[round_])

    def one_round(round_: int) -> None:
        for future in [pool.submit(step_all, i, round_) for i, pool in enumerate(pools)]:
            future.result()

    for round_ in range(10):
        one_round(round_)
    start = time.perf_counter()
    for round_ in range(10, steps + 10):
        one_round(round_)
    elapsed = time.perf_counter() - start
    for pool, envs_of in zip(pools, homes):
        for future in [pool.submit(env.close) for env in envs_of]:
            future.result()
        pool.shutdown()
    return elapsed / (steps * envs * threads) * 1e3


def child(args: argparse.Namespace) -> None:
    """One setting's figures, as JSON on stdout."""
    print(json.dumps({str(t): measure(args.size, args.envs, t, args.steps) for t in (1, 2)}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=64, help="camera size (the shipped policies read 64)")
    parser.add_argument("--envs", type=int, default=8, help="envs per thread")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    results = {}
    for name, value in SETTINGS.items():
        env = {**os.environ, "LP_NUM_THREADS": value}
        command = [sys.executable, __file__, "--child", "--size", str(args.size), "--envs", str(args.envs)]
        done = subprocess.run([*command, "--steps", str(args.steps)], env=env, cwd=ROOT, capture_output=True, text=True)
        if done.returncode != 0:
            sys.exit(f"{name} failed:\n{done.stderr[-2000:]}")
        results[name] = json.loads(done.stdout.strip().splitlines()[-1])
    base = results["Mesa default (baseline)"]["1"]
    print(f"{args.size}x{args.size}, both cameras, {args.envs} envs per thread, {args.steps} rounds")
    print(f"{'setting':<26}{'1 env thread (ms/step)':>26}{'2 env threads (ms/step)':>26}")
    for name, ms in results.items():
        cells = "".join(f"{ms[t]:>17.3f} ({base / ms[t]:.2f}x)" for t in ("1", "2"))
        print(f"{name:<26}{cells}")
    print("ratios: the baseline's one-thread ms per step over each figure (higher is faster)")


if __name__ == "__main__":
    main()
