"""`vla-steer --help` start-up time against a bare interpreter start (the named baseline).

Run: `python benchmarks/cli_startup.py [--repeats 10]`. Target: --help under one second.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time


def best_time(command: list[str], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run(command, check=True, capture_output=True)
        times.append(time.perf_counter() - start)
    return min(times), statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    bare = best_time([sys.executable, "-c", "pass"], args.repeats)
    cli = best_time([sys.executable, "-m", "steering.cli", "--help"], args.repeats)
    print(f"bare python start (baseline): best {bare[0] * 1000:6.0f} ms, median {bare[1] * 1000:6.0f} ms")
    print(f"vla-steer --help:             best {cli[0] * 1000:6.0f} ms, median {cli[1] * 1000:6.0f} ms")
    print(f"ratio (median):               {cli[1] / bare[1]:6.2f}x; target < 1 s: {'PASS' if cli[1] < 1 else 'FAIL'}")


if __name__ == "__main__":
    main()
