"""Steering costs on the tiny VLA: an active intervention per action, and experiment throughput.

1. Intervention cost. Baseline (named): ``adapter.act`` with no intervention (unsteered), timed
   interleaved with the same call under a Häon-style neuron override (20 neurons spread over
   every layer, alpha 6) and under a residual-vector addition at the middle layer. Target: an
   active intervention costs at most 5 % per action.
2. Throughput. Baseline (named): the same experiment spec run with 1 worker (in-process); then with
   2 workers (process pool, one model per worker, each spawned, importing torch and MuJoCo and
   loading the model). Target: at least 1.7x more episodes per second. Wall-clock ratios at two
   run lengths, and the steady-state ratio from their difference (start-up cancels out).

Run: ``python benchmarks/steering_cost.py [--model DIR] [--repeats 200] [--episodes 8 32]``.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from contextlib import nullcontext
from pathlib import Path

import torch
from action_latency import observation

from interp.adapters.inspect import load_adapter
from interp.interventions import NeuronOverride, VectorAdd
from interp.models import checkpoint_path
from steering.experiment.run import run_experiment
from steering.experiment.validation import parse_spec


def intervention_cost(model: Path, repeats: int) -> dict[str, float]:
    adapter = load_adapter(model)
    obs, instruction = observation(64)
    spec = adapter.group(None)
    neurons = tuple(layer * spec.d_ffn + 37 * k % spec.d_ffn for layer in range(spec.n_layers) for k in range(5))
    vector = torch.randn(spec.d_model, generator=torch.Generator().manual_seed(0))
    contexts = {
        "unsteered (baseline)": nullcontext,
        "neuron override (20 neurons)": lambda: NeuronOverride(neurons, 6.0).apply(adapter),
        "residual vector add": lambda: VectorAdd(spec.n_layers // 2, vector, 2.0).apply(adapter),
    }
    times: dict[str, list[float]] = {name: [] for name in contexts}
    for _ in range(20):
        adapter.act(obs, instruction)
    for _ in range(repeats):  # interleaved: load changes hit every variant alike
        for name, make in contexts.items():
            with make():
                start = time.perf_counter()
                adapter.act(obs, instruction)
                times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def experiment_seconds(model: Path, workers: int, episodes: int) -> float:
    spec = parse_spec(
        {
            "name": "bench",
            "model": str(model),
            "tasks": ["open_drawer"],
            "episodes": episodes,
            "max_steps": 100,
            "gifs": 0,
            "image_size": 64,
            "conditions": [{"name": "unsteered", "type": "unsteered"}],
        }
    )
    out = Path(tempfile.mkdtemp(prefix=f"bench_w{workers}_"))
    start = time.perf_counter()
    run_experiment(spec, out, workers=workers, quiet=True)
    elapsed = time.perf_counter() - start
    shutil.rmtree(out)
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model", type=Path, default=None, help="policy directory (default: the shipped tiny VLA)")
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--episodes", type=int, nargs=2, default=[8, 32], metavar=("SHORT", "LONG"))
    args = parser.parse_args()
    model = args.model or checkpoint_path()
    torch.set_num_threads(1)
    medians = intervention_cost(model, args.repeats)
    base = medians["unsteered (baseline)"]
    print(f"per action, one thread, median of {args.repeats} interleaved calls")
    for name, median in medians.items():
        print(f"  {name:30s} {median * 1e3:7.2f} ms   {100 * (median / base - 1):+6.1f} % vs unsteered")
    short, long = args.episodes
    seconds = {(w, n): experiment_seconds(model, w, n) for n in (short, long) for w in (1, 2)}
    print("experiment, open_drawer, 100 max steps, wall seconds including worker start-up")
    for n in (short, long):
        one, two = seconds[1, n], seconds[2, n]
        print(
            f"  {n:3d} episodes: 1 worker (baseline) {one:7.2f} s, 2 workers {two:7.2f} s, throughput {one / two:5.2f}x"
        )
    per_episode = {w: (seconds[w, long] - seconds[w, short]) / (long - short) for w in (1, 2)}
    print(
        f"  steady state (episodes {short}->{long}): {per_episode[1]:.3f} vs {per_episode[2]:.3f} s per episode, "
        f"throughput {per_episode[1] / per_episode[2]:5.2f}x (target >= 1.7x); start-up of the 2-worker pool "
        f"{seconds[2, short] - short * per_episode[2]:.1f} s"
    )


if __name__ == "__main__":
    main()
