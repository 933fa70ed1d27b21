"""`vla-steer --help` start-up time against a bare interpreter start (the named baseline).

Run: `python benchmarks/cli_startup.py [--repeats 10]`. Target: --help under 0.5 s. Times the console
script and `python -m steering.cli` (the steering.cli package: typer and the standard library only;
every command imports its project modules when it runs).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

TARGET_S = 0.5


def best_time(command: list[str], repeats: int) -> tuple[float, float]:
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
    script = Path(sys.executable).with_name("vla-steer")
    rows = [
        ("bare python start (baseline)", [sys.executable, "-c", "pass"]),
        ("python -m steering.cli --help", [sys.executable, "-m", "steering.cli", "--help"]),
    ]
    if script.is_file():
        rows.append(("vla-steer --help", [str(script), "--help"]))
    bare = None
    for label, command in rows:
        best, median = best_time(command, args.repeats)
        bare = bare or median
        verdict = (
            ""
            if command[-1] == "pass"
            else (
                f"; {median / bare:5.2f}x the baseline; target < {TARGET_S} s: "
                f"{'PASS' if median < TARGET_S else 'FAIL'}"
            )
        )
        print(f"{label:<32} best {best * 1000:6.0f} ms, median {median * 1000:6.0f} ms{verdict}")


if __name__ == "__main__":
    main()
