"""Action fidelity of several SAEs on the same logged frames, spread over every demo file.

`vla-steer sae eval` / `sae sweep` take the first N frames in file order (for the held-out suite at
stride 40 and N = 200 those are the three bowl tasks only). This script takes N frames evenly spaced
over all frames at the given stride (every task and style), runs the policy's reference and the
zero- / mean-ablation conditions once (sae.metrics.FidelityProbe), and scores each SAE, printing a
markdown table: fraction of the zero / mean-ablation action gap recovered, frames with an
unchanged action, and the largest single action change.

    .venv/bin/python benchmarks/sae_action_fidelity.py --model M --demos DIR --layer 2 --frames 600 SAE_DIR...
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("saes", nargs="+", help="SAELens directories (NAME=DIR to name a row)")
    parser.add_argument("--model", required=True)
    parser.add_argument("--demos", required=True, help="held-out LIBERO-format demos")
    parser.add_argument("--layer", type=int, default=2)
    parser.add_argument("--positions", default="instruction")
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--stride", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from interp.activations import demo_frames
    from interp.adapters.inspect import load_adapter
    from sae.io import load_sae
    from sae.metrics import FidelityProbe

    every = list(demo_frames(args.demos, stride=args.stride))
    pick = np.linspace(0, len(every) - 1, min(args.frames, len(every))).round().astype(int)
    frames = [every[i] for i in sorted(set(pick))]
    tasks = sorted({f.task for f in frames})
    probe = FidelityProbe(load_adapter(args.model), frames, args.layer, args.positions)
    print(
        f"{len(frames)} frames from {len(tasks)} tasks, {len({f.episode for f in frames})} episodes; "
        f"zero / mean ablation: mean |da| {probe.ablations['zero']['mean_abs_error']:.3g} / "
        f"{probe.ablations['mean']['mean_abs_error']:.3g}"
    )
    print("| SAE | recovered vs zero | recovered vs mean | frames unchanged | largest |da| |")
    print("|---|---|---|---|---|")
    for item in args.saes:
        name, _, path = item.rpartition("=")
        report = probe.score(load_sae(path))
        sae = report["conditions"]["sae"]
        print(
            f"| {name or path} | {report['recovered_vs_zero']:.3f} | {report['recovered_vs_mean']:.3f} | "
            f"{sae['agreement']:.1%} | {sae['max_abs_error']:.3g} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
