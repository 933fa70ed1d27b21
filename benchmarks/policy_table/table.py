"""Markdown table of benchmarks/policy_table/build.sh's runs: per cell, each model's success (Wilson
95 % CI), displacement per step (bootstrap 95 % CI) and length; per task with both speeds, the
quickly/slowly displacement ratio (bootstrap 95 % CI over episodes of both cells).

    .venv/bin/python benchmarks/policy_table/table.py WORK_DIR MODEL [MODEL ...] [--paired A,B]

``--paired A,B``: per cell both ran, B's successes against A's on the same seeds (McNemar's exact
test over the discordant pairs) and the paired difference of displacement per step.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from rollouts.metrics import (
    bootstrap_mean_ci,
    mcnemar_exact,
    paired_comparison,
    wilson_interval,
)


def episodes(run: Path) -> list[dict]:
    with open(run / "episodes.jsonl") as f:
        return [json.loads(line) for line in f if line.strip()]


def cell_text(records: list[dict]) -> str:
    ok = sum(bool(r["success"]) for r in records)
    low, high = wilson_interval(ok, len(records))
    disp = [1000 * r["metrics"]["displacement_per_step"] for r in records]
    d_low, d_high = bootstrap_mean_ci(disp)
    length = np.mean([r["length"] for r in records])
    return (
        f"{ok}/{len(records)} ({100 * ok / len(records):.0f} %, {100 * low:.0f}-{100 * high:.0f}) | "
        f"{np.mean(disp):.2f} [{d_low:.2f}, {d_high:.2f}] | {length:.0f}"
    )


def ratio_text(quick: list[dict], slow: list[dict], resamples: int = 2000) -> str:
    q = np.array([r["metrics"]["displacement_per_step"] for r in quick])
    s = np.array([r["metrics"]["displacement_per_step"] for r in slow])
    rng = np.random.default_rng(0)
    boot = [
        q[rng.integers(0, len(q), len(q))].mean() / s[rng.integers(0, len(s), len(s))].mean() for _ in range(resamples)
    ]
    return f"{q.mean() / s.mean():.2f}x [{np.quantile(boot, 0.025):.2f}, {np.quantile(boot, 0.975):.2f}]"


def paired_text(a: list[dict], b: list[dict]) -> str:
    by_seed = {r["seed"]: r for r in a}
    pairs = [(by_seed[r["seed"]], r) for r in b if r["seed"] in by_seed]
    test = mcnemar_exact([bool(y["success"]) for _, y in pairs], [bool(x["success"]) for x, _ in pairs])
    disp = paired_comparison(
        [1000 * y["metrics"]["displacement_per_step"] for _, y in pairs],
        [1000 * x["metrics"]["displacement_per_step"] for x, _ in pairs],
    )
    wins = sum(bool(y["success"]) and not bool(x["success"]) for x, y in pairs)
    losses = sum(bool(x["success"]) and not bool(y["success"]) for x, y in pairs)
    return (
        f"{sum(bool(x['success']) for x, _ in pairs)}/{len(pairs)} -> {sum(bool(y['success']) for _, y in pairs)}/"
        f"{len(pairs)} | +{wins} / -{losses}, p = {test['p_mcnemar']:.3g} | {disp['mean_difference']:+.2f} mm "
        f"[{disp['difference_ci95'][0]:+.2f}, {disp['difference_ci95'][1]:+.2f}]"
    )


def main(work: Path, models: list[str], paired: tuple[str, str] | None = None) -> None:
    labels = [Path(m).name for m in models]
    cells = sorted(p.name for p in (work / labels[0]).iterdir() if (p / "episodes.jsonl").is_file())
    head = " | ".join(f"{m} success (95 % CI) | {m} mm/step [95 % CI] | {m} length" for m in labels)
    print(f"| cell | {head} |")
    print("|---|" + "---|" * (3 * len(labels)))
    loaded = labels + [m for m in (paired or ()) if m not in labels]
    runs = {
        m: {c: recs for c in cells if (work / m / c / "episodes.jsonl").is_file() and (recs := episodes(work / m / c))}
        for m in loaded
    }
    for cell in cells:
        print(
            f"| {cell} | "
            + " | ".join(cell_text(runs[m][cell]) if cell in runs[m] else "- | - | -" for m in labels)
            + " |"
        )
    for m in labels:
        ok = sum(bool(r["success"]) for c in runs[m].values() for r in c)
        n = sum(len(c) for c in runs[m].values())
        default = [r for c, recs in runs[m].items() if c.endswith("_default") for r in recs]
        print(
            f"\n{m}: {ok}/{n} over all cells; default style {sum(bool(r['success']) for r in default)}/{len(default)}; "
            f"cells >= 80 %: {sum(np.mean([bool(r['success']) for r in c]) >= 0.8 for c in runs[m].values())}"
            f"/{len(runs[m])}"
        )
        for task in sorted({c.rsplit("_", 1)[0] for c in runs[m]}):
            if f"{task}_quickly" in runs[m] and f"{task}_slowly" in runs[m]:
                print(
                    f"  {task} quickly/slowly displacement: "
                    f"{ratio_text(runs[m][f'{task}_quickly'], runs[m][f'{task}_slowly'])}"
                )

    if paired:
        a, b = paired
        print(
            f"\n| cell | success {a} -> {b} (same seeds) | discordant pairs, McNemar exact "
            f"| displacement {b} - {a} [95 % CI] |"
        )
        print("|---|---|---|---|")
        for cell in cells:
            if cell in runs.get(a, {}) and cell in runs.get(b, {}):
                print(f"| {cell} | {paired_text(runs[a][cell], runs[b][cell])} |")


if __name__ == "__main__":
    args = sys.argv[2:]
    pair = None
    if "--paired" in args:
        at = args.index("--paired")
        pair = tuple(args[at + 1].split(","))
        args = args[:at] + args[at + 2 :]
    main(Path(sys.argv[1]), args, pair)
