"""The tiny pi0.5's training losses on held-out demos: does a run's loss tell how it will do in
closed loop?

Training runs of one preset differ in closed loop by far more than their final training losses
suggest (RESULTS.md). This script scores saved policies on frames of demos they never trained on,
with the training objective itself and the same draws for every model: the flow-matching loss
(the same frames, noise and flow times for each model, from ``--seed``), the knowledge expert's
bin-token cross-entropy and, where the model has one, its scene-head loss. One row per model.

Run: ``python benchmarks/pi05_heldout_loss.py HELDOUT_DEMOS MODEL [MODEL ...] [--frames 1024]``
(held-out demos: ``vla-steer collect --suite default --seed 5000 --episodes 2 --out heldout/``).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from interp.models.tiny_pi05 import load_pi05
from interp.models.train_pi05 import (
    ChunkBatches,
    flow_matching_loss,
    knowledge_losses,
    load_chunk_frames,
)


def heldout_losses(model_dir: str, demos: str, frames: int, seed: int, batch: int = 64) -> dict[str, float]:
    """Mean losses over ``frames`` held-out frames drawn (with their noise and times) from ``seed``."""
    policy = load_pi05(model_dir).eval()
    data = load_chunk_frames(demos, policy.config.cameras, policy.config.chunk)
    batches, generator = ChunkBatches(data, policy), torch.Generator().manual_seed(seed)
    sums: dict[str, float] = {}
    with torch.no_grad():
        for _ in range(max(1, frames // batch)):
            sample = batches.sample(batch, generator)
            knowledge, prefix = knowledge_losses(policy, sample)
            for key, value in {"flow": flow_matching_loss(policy, sample, generator, prefix), **knowledge}.items():
                sums[key] = sums.get(key, 0.0) + float(value)
    return {key: total / max(1, frames // batch) for key, total in sums.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("demos")
    parser.add_argument("models", nargs="+")
    parser.add_argument("--frames", type=int, default=1024)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rows = {m: heldout_losses(m, args.demos, args.frames, args.seed) for m in args.models}
    keys = sorted({k for r in rows.values() for k in r})
    print(f"held-out losses over {args.frames} frames of {args.demos} (draws from seed {args.seed})")
    print("| model | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    for model, row in rows.items():
        print(f"| {model} | " + " | ".join(f"{row[k]:.4f}" if k in row else "-" for k in keys) + " |")
    if len(rows) > 2:
        flows = np.array([r["flow"] for r in rows.values()])
        print(f"flow loss: mean {flows.mean():.4f}, spread between models (sd) {flows.std(ddof=1):.4f}")


if __name__ == "__main__":
    main()
