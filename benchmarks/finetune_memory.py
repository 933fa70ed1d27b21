"""Peak memory while fine-tuning an SAE encoder from stores of growing size: it must stay flat.

Baseline (named, same run): the smallest store. For each store size a fresh process loads the SAE,
opens the store and runs ``sae.finetune.finetune_encoder`` (the shuffled out-of-core reader, Adam,
batch 128) for a fixed number of steps; it reports its peak RSS above its own RSS once everything
is imported and loaded. A reader that loaded the file, or an index that grew with it, would show
as memory growing with the store. (The 10-million-row, 41 GB scale of the paper is 5x the largest
store here; the bound is the mixing buffer, not the file.)

Run: ``python benchmarks/finetune_memory.py [--gb 1 8] [--d 2048] [--d-sae 4096] [--steps 300]``.
The stores (float16) are written to a temp directory and deleted afterwards.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from activation_reader import write_store

CHILD = r"""
import json, resource, sys
import psutil, torch
from interp.activations import ActivationStore
from sae.finetune import FinetuneConfig, finetune_encoder
from sae.io import load_sae
torch.set_num_threads(1)
store_path, sae_dir, steps = sys.argv[1], sys.argv[2], int(sys.argv[3])
base = load_sae(sae_dir, training=True)
store = ActivationStore(store_path)
start_rss = psutil.Process().memory_info().rss

class Enough(Exception):
    pass

def stop(step, entry):
    if step >= steps:
        raise Enough

try:
    finetune_encoder(base, store, FinetuneConfig(epochs=1, batch_size=128, scale_estimate_rows=100_000),
                     quiet=True, callback=stop)
except Enough:
    pass
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"rows": store.n_rows, "start_rss": start_rss, "peak_rss": peak}))
"""


def make_sae(directory: Path, d: int, d_sae: int) -> Path:
    import torch
    from sae_lens import StandardTrainingSAE, StandardTrainingSAEConfig

    torch.manual_seed(0)
    StandardTrainingSAE(StandardTrainingSAEConfig(d_in=d, d_sae=d_sae, l1_coefficient=3e-5)).save_inference_model(
        directory
    )
    return directory


def measure(store: Path, sae_dir: Path, steps: int) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(store), str(sae_dir), str(steps)], check=True, capture_output=True, text=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--gb", type=float, nargs="+", default=[1, 8])
    parser.add_argument("--d", type=int, default=2048)
    parser.add_argument("--d-sae", type=int, default=4096)
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="ft_memory_") as tmp:
        tmp = Path(tmp)
        sae_dir = make_sae(tmp / "sae", args.d, args.d_sae)
        results = []
        for gb in sorted(args.gb):
            path = tmp / f"store_{gb:g}gb.h5"
            rows = int(gb * 2**30 / (2 * args.d))
            write_store(path, rows, args.d)
            results.append((gb, measure(path, sae_dir, args.steps)))
            path.unlink()
    base = results[0][1]["peak_rss"] - results[0][1]["start_rss"]
    print(f"d_in {args.d}, d_sae {args.d_sae}, float16 stores, {args.steps} steps of batch 128, 1 thread")
    for gb, r in results:
        above = r["peak_rss"] - r["start_rss"]
        print(
            f"store {gb:g} GiB ({r['rows']:,} rows): start RSS {r['start_rss'] / 2**20:7.0f} MiB, "
            f"peak {r['peak_rss'] / 2**20:7.0f} MiB, peak above start {above / 2**20:6.0f} MiB "
            f"({above / base:4.2f}x the {results[0][0]:g} GiB baseline)"
        )


if __name__ == "__main__":
    main()
