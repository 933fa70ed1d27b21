"""Training runs side by side: is a preset better than another, or is it one run's luck?

One table per training run (benchmarks/policy_table/pi05.sh) scores that run; runs of one preset
on different training seeds can differ by far more than the table's own sampling noise (RESULTS.md
has measured cases). This script takes arms of runs, each arm a preset (or weights) and
its runs in training-seed order, all tabled in one WORK_DIR on the same evaluation seeds:

    .venv/bin/python benchmarks/policy_table/runs.py WORK_DIR ARM=RUN,RUN,... [ARM=RUN,...]

Per run: default-style successes, all cells, cells >= 80 %, the quickly/slowly displacement ratios.
Per arm: the mean over runs with a t interval (runs are the unit: the question is about the
preset, not one set of weights), the standard deviation between runs, and how much of it the
table's binomial noise explains (the rest is the spread between training runs). For every later
arm against the first, when both hold runs of the same training seeds in the same order: the
per-run differences and their mean with a t interval, and an exact McNemar test over all
episode pairs (same training seed, same evaluation seed), in the default style and over all cells.
That test asks whether these weights differ from those; only the run-level interval speaks to the presets.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy import stats
from table import (
    episodes,  # the sibling script (this directory is on sys.path when run as a script)
)

from rollouts.metrics import mcnemar_exact


def run_cells(work: Path, run: str) -> dict[str, list[dict]]:
    if not (work / run).is_dir():
        raise SystemExit(f"{work / run}: no such run directory (the table of model RUN: pi05.sh RUN {work})")
    cells = {p.name: episodes(p) for p in sorted((work / run).iterdir()) if (p / "episodes.jsonl").is_file()}
    if not cells:
        raise SystemExit(f"{work / run}: no cell with an episodes.jsonl (benchmarks/policy_table/pi05.sh writes them)")
    return cells


def speed_ratios(cells: dict[str, list[dict]]) -> dict[str, float]:
    def mean_disp(records):
        return np.mean([r["metrics"]["displacement_per_step"] for r in records])

    tasks = sorted({c.rsplit("_", 1)[0] for c in cells})
    return {
        t: mean_disp(cells[f"{t}_quickly"]) / mean_disp(cells[f"{t}_slowly"])
        for t in tasks
        if f"{t}_quickly" in cells and f"{t}_slowly" in cells
    }


def default_episodes(cells: dict[str, list[dict]]) -> dict[tuple[str, int], bool]:
    return all_episodes({c: recs for c, recs in cells.items() if c.endswith("_default")})


def all_episodes(cells: dict[str, list[dict]]) -> dict[tuple[str, int], bool]:
    return {(c, r["seed"]): bool(r["success"]) for c, recs in cells.items() for r in recs}


def mean_interval(values: list[float]) -> str:
    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        return f"{values.mean():.1f} (one run: no interval)"
    half = stats.t.ppf(0.975, len(values) - 1) * values.std(ddof=1) / np.sqrt(len(values))
    return f"{values.mean():.1f} [{values.mean() - half:.1f}, {values.mean() + half:.1f}]"


def describe_arm(name: str, runs: dict[str, dict[str, list[dict]]]) -> None:
    print(f"\n{name}:")
    successes = []
    for run, cells in runs.items():
        default = default_episodes(cells)
        everything = list(all_episodes(cells).values())
        good = sum(np.mean([bool(r["success"]) for r in recs]) >= 0.8 for recs in cells.values())
        ratios = ", ".join(f"{t} {v:.2f}x" for t, v in speed_ratios(cells).items())
        successes.append(sum(default.values()))
        print(
            f"  {run}: default style {sum(default.values())}/{len(default)}; all {sum(everything)}/{len(everything)}; "
            f"cells >= 80 %: {good}/{len(cells)}; quickly/slowly {ratios}"
        )
    n = len(default_episodes(next(iter(runs.values()))))
    print(f"  mean default-style successes over {len(runs)} runs (95 % t interval): {mean_interval(successes)} of {n}")
    if len(successes) > 1:
        p = np.mean(successes) / n
        between, binomial = np.std(successes, ddof=1), np.sqrt(n * p * (1 - p))
        spread = np.sqrt(max(between**2 - binomial**2, 0.0))
        print(
            f"  sd between runs {between:.1f}; the table's binomial noise alone {binomial:.1f}; "
            f"the training runs' own spread {spread:.1f}"
        )


def compare(first: str, other: str, runs_a: dict, runs_b: dict) -> None:
    """Per run and pooled over runs, in the default style and over all cells."""
    for label, pick in (("default style", default_episodes), ("all cells", all_episodes)):
        differences, treated, control = [], [], []
        for cells_a, cells_b in zip(runs_a.values(), runs_b.values()):
            a, b = pick(cells_a), pick(cells_b)
            shared = sorted(a.keys() & b.keys())
            differences.append(sum(b[k] for k in shared) - sum(a[k] for k in shared))
            control += [a[k] for k in shared]
            treated += [b[k] for k in shared]
        test = mcnemar_exact(treated, control)
        print(
            f"\n{other} - {first}, {label}, run by run: {differences}; mean (the presets' difference) "
            f"{mean_interval(differences)}"
        )
        print(
            f"  these weights against those, episode pairs {test['n']}: +{test['gained']} / -{test['lost']}, exact "
            f"McNemar p = {test['p_mcnemar']:.3g} (blind to the spread between runs: not a test of the presets)"
        )


def main(work: Path, arms: list[str]) -> None:
    parsed = {}
    for arm in arms:
        name, _, runs = arm.partition("=")
        if not name or not runs:
            raise SystemExit(f"{arm!r}: expected ARM=RUN,RUN,... (run directories under {work})")
        parsed[name] = {run: run_cells(work, run) for run in runs.split(",")}
    for name, runs in parsed.items():
        describe_arm(name, runs)
    first = next(iter(parsed))
    for other in list(parsed)[1:]:
        if len(parsed[other]) == len(parsed[first]):
            compare(first, other, parsed[first], parsed[other])


if __name__ == "__main__":
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    main(Path(sys.argv[1]), sys.argv[2:])
