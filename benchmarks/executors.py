"""The same experiment on Ray (2 local workers) against the local process pool (2 workers, the
named baseline), in one run: wall-time ratio and Ray's scheduling overhead per episode.

Run: `python benchmarks/executors.py [--episodes 12]` (needs the [ray] extra).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from steering.experiment.run import run_experiment
from steering.experiment.validation import parse_spec


def timed_run(spec, executor: str, workers: int) -> float:
    out = Path(tempfile.mkdtemp(prefix=f"bench_{executor}_"))
    start = time.perf_counter()
    run_experiment(spec, out, workers=workers, quiet=True, executor=executor)
    elapsed = time.perf_counter() - start
    shutil.rmtree(out)
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--max-steps", type=int, default=100)
    args = parser.parse_args()
    spec = parse_spec(
        {
            "name": "bench",
            "model": "expert",
            "tasks": ["open_drawer", "bowl_on_plate"],
            "episodes": args.episodes,
            "max_steps": args.max_steps,
            "gifs": 0,
            "image_size": 64,
            "conditions": [{"name": "unsteered", "type": "unsteered"}],
        }
    )
    n = 2 * args.episodes
    one = timed_run(spec, "local", 1)
    local = timed_run(spec, "local", 2)
    ray = timed_run(spec, "ray", 2)
    print(f"{n} episodes (expert policy, rendering 64x64), wall seconds including worker start-up")
    print(f"local, 1 worker:               {one:7.2f} s")
    print(f"local pool, 2 workers (baseline): {local:7.2f} s   speed-up over 1 worker {one / local:5.2f}x")
    print(f"ray, 2 local workers:          {ray:7.2f} s   ratio ray/local-pool {ray / local:5.2f}x")
    print(f"ray overhead per episode:      {(ray - local) / n * 1000:7.1f} ms (start-up included)")


if __name__ == "__main__":
    main()
