"""What a tiny pi0.5 training step costs at each batch size, thread count and worker count.

The default preset trains 3000 steps of batch 32. This script times that step
(``train_pi05.fit_step``: one prefix pass for both experts' losses, backward, clip, AdamW) on a
policy of the preset's sizes and the real demos: in one process for every (batch, threads) pair
asked, in interleaved rounds (the machine is shared: each round measures every pair once, the
median over rounds is reported); then, with ``--workers W``, the same step data-parallel
(:mod:`interp.models.data_parallel`: W processes of one thread, each taking 1/W of the batch and
averaging gradients) for every batch in ``--team-batches``. It prints seconds per step and frames
per second, each as a ratio against the first pair named, measured in the same run.

Run: ``python benchmarks/pi05_train_step.py DEMOS [--pairs 32x2 32x1] [--workers 2 --team-batches 32 64]``.
The weights are the freshly initialised policy's (no base LM pretraining): the step's cost does not
depend on the values, only on the shapes.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from interp.models.corpus import build_corpus
from interp.models.data_parallel import Team, run_team
from interp.models.tiny_pi05 import TinyPI05Policy
from interp.models.train import _make_optimizer
from interp.models.train_pi05 import (
    PI05_PRESETS,
    ChunkBatches,
    _schedule,
    fit_step,
    load_chunk_frames,
    pi05_tokenizer,
    policy_norm,
)
from vla_steer.threads import cpu_settings


def parse_pair(text: str) -> tuple[int, int]:
    batch, _, threads = text.partition("x")
    if not (batch.isdigit() and threads.isdigit() and int(batch) > 0 and int(threads) > 0):
        raise SystemExit(f"--pairs {text!r}: expected BATCHxTHREADS, e.g. 32x2")
    return int(batch), int(threads)


def build(demos: str, preset_name: str) -> tuple[TinyPI05Policy, ChunkBatches]:
    """A freshly initialised policy of the preset's sizes (the same in every process) and its batches."""
    preset = PI05_PRESETS[preset_name]
    data = load_chunk_frames(demos, ("agentview", "eye_in_hand"), preset.chunk)
    tokenizer = pi05_tokenizer(build_corpus(0, preset.schedule.corpus_sentences))
    config = preset.config(
        len(tokenizer), data.image_size, len(data.scene_names) if preset.schedule.scene_weight else 0
    )
    torch.manual_seed(0)
    policy = TinyPI05Policy(config, tokenizer, policy_norm(data)).train()
    return policy, ChunkBatches(data, policy)


def time_steps(policy, batches, preset, batch: int, steps: int, seed: int, team: Team = Team.solo()) -> float:
    """Seconds per step (``batch`` is the whole step's; each worker takes its share) after one untimed step."""
    plan = preset.schedule
    opt = _make_optimizer(policy, plan.lr, plan.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _schedule(plan, plan.steps))
    gen = team.generator(seed)
    fit_step(policy, batches, preset, batch, gen, opt, sched, team)
    team.mean(torch.zeros(1))  # a barrier: every worker starts the clock together
    start = time.perf_counter()
    for _ in range(steps):
        fit_step(policy, batches, preset, batch, gen, opt, sched, team)
    team.mean(torch.zeros(1))
    return (time.perf_counter() - start) / steps


def team_worker(
    team: Team, demos: str, preset_name: str, batches_asked: list[int], steps: int, rounds: int, out: Path
) -> None:
    policy, batches = build(demos, preset_name)
    team.start_in_sync(policy)
    preset = PI05_PRESETS[preset_name]
    seconds = {
        b: [time_steps(policy, batches, preset, b, steps, r, team) for r in range(rounds)] for b in batches_asked
    }
    if team.leads:
        out.write_text(json.dumps({str(b): v for b, v in seconds.items()}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("demos")
    parser.add_argument("--preset", default="default")
    parser.add_argument("--pairs", nargs="+", default=["32x2", "32x1", "64x1"])
    parser.add_argument("--workers", type=int, default=0, help="also time W data-parallel processes (0: no)")
    parser.add_argument("--team-batches", nargs="+", type=int, default=[32, 64])
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    pairs, preset = [parse_pair(p) for p in args.pairs], PI05_PRESETS[args.preset]
    policy, batches = build(args.demos, args.preset)
    rows = {}
    for pair in pairs:
        rows[f"{pair[0]} x {pair[1]} threads"] = (pair[0], [])
    for round_ in range(args.rounds):
        for pair in pairs:
            with cpu_settings(pair[1]):
                rows[f"{pair[0]} x {pair[1]} threads"][1].append(
                    time_steps(policy, batches, preset, pair[0], args.steps, round_)
                )
    if args.workers:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "team.json"
            run_team(
                team_worker, args.workers, args.demos, args.preset, args.team_batches, args.steps, args.rounds, out
            )
            for batch, seconds in json.loads(out.read_text()).items():
                rows[f"{batch} over {args.workers} workers x 1 thread"] = (int(batch), seconds)
    base_name = next(iter(rows))
    base_batch, base_step = rows[base_name][0], float(np.median(rows[base_name][1]))
    print(
        f"preset {args.preset}: median of {args.rounds} rounds of {args.steps} steps; "
        f"baseline {base_name} = {base_step:.3f} s/step"
    )
    print("| batch x threads (or workers) | s/step | step vs baseline | frames/s | frames/s vs baseline |")
    print("|---|---|---|---|---|")
    for name, (batch, seconds) in rows.items():
        step = float(np.median(seconds))
        print(
            f"| {name} | {step:.3f} | {step / base_step:.2f}x | {batch / step:.0f} | "
            f"{batch / step / (base_batch / base_step):.2f}x |"
        )


if __name__ == "__main__":
    main()
