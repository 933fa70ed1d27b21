"""Encoder-only fine-tuning throughput (activations per second) against sae-lens's own trainer.

Baseline (named, same run): ``sae_lens.SAETrainer`` on the same SAE (decoder frozen with
``requires_grad_(False)``, the v6 recipe), the same hyperparameters (Adam, lr 1e-4, L1 3e-5,
batch 128) and the same data: batches from the same ActivationStore reader. Both optimise the
identical sae-lens loss (tests/sae/test_finetune.py checks they reach the same weights).

Also printed, to say what limits the loop: the reader alone (batches per second with no training),
sae-lens's trainer fed from tensors already in memory (training with no reader at all), and the
GEMM rate our loop reaches (four GEMMs a step with the decoder frozen: 8 * batch * d_in * d_sae
FLOPs). Where we gain: fused Adam (one kernel instead of a per-tensor loop) and, on a GPU, no
host sync per step (sae-lens's dead-feature update indexes with a boolean mask every step).

Run: `python benchmarks/sae_finetune.py [--d 256] [--d-sae 2048] [--rows 16384] [--threads 1]`.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from interp.activations import ActivationStore, ActivationWriter, StoreSpec


def make_inputs(tmp: Path, rows: int, d: int, d_sae: int) -> tuple[Path, Path]:
    from sae_lens import StandardTrainingSAE, StandardTrainingSAEConfig

    store = tmp / "acts.h5"
    x = np.random.default_rng(0).standard_normal((rows, d)).astype(np.float16)
    with ActivationWriter(store, StoreSpec(d, "float16", "bench", 0, "bench", "all"), overwrite=True) as w:
        w.append(x, episode=np.arange(rows), step=0)
    torch.manual_seed(0)
    sae = StandardTrainingSAE(StandardTrainingSAEConfig(d_in=d, d_sae=d_sae, l1_coefficient=3e-5))
    sae.save_inference_model(tmp / "sae")
    return store, tmp / "sae"


def sae_lens_trainer(sae_dir: Path, batches, samples: int, lr: float, l1: float) -> float:
    """Seconds for ``SAETrainer.fit`` over ``samples`` rows, decoder frozen."""
    from sae_lens import SAETrainer
    from sae_lens.config import SAETrainerConfig

    from sae.io import load_sae

    sae = load_sae(sae_dir, training=True).sae
    sae.cfg.l1_coefficient = l1
    sae.W_dec.requires_grad_(False)
    sae.b_dec.requires_grad_(False)
    trainer = SAETrainer(
        SAETrainerConfig(total_training_samples=samples, train_batch_size_samples=128, lr=lr, lr_end=lr),
        sae,
        data_provider=batches,
    )
    start = time.perf_counter()
    trainer.fit()
    return time.perf_counter() - start


def ours(sae_dir: Path, store: ActivationStore, lr: float, l1: float) -> float:
    from sae.finetune import FinetuneConfig, finetune_encoder
    from sae.io import load_sae

    base = load_sae(sae_dir, training=True)
    config = FinetuneConfig(lr=lr, l1_coefficient=l1, batch_size=128, epochs=1)
    start = time.perf_counter()
    finetune_encoder(base, store, config, quiet=True)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--d", type=int, default=256)
    parser.add_argument("--d-sae", type=int, default=2048)
    parser.add_argument("--rows", type=int, default=16384)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    lr, l1 = 1e-4, 3e-5
    with tempfile.TemporaryDirectory() as tmp:
        store_path, sae_dir = make_inputs(Path(tmp), args.rows, args.d, args.d_sae)
        with ActivationStore(store_path) as store:
            n = store.n_rows // 128 * 128  # the trainer runs whole batches; our epoch has one short batch at most
            times = {"ours": [], "sae_lens": [], "sae_lens_in_memory": [], "reader": []}
            for _ in range(args.repeats):
                times["sae_lens"].append(sae_lens_trainer(sae_dir, store.iter_batches(128), n, lr, l1))
                times["ours"].append(ours(sae_dir, store, lr, l1))
                in_memory = list(store.iter_batches(128))
                times["sae_lens_in_memory"].append(sae_lens_trainer(sae_dir, iter(in_memory), n, lr, l1))
                start = time.perf_counter()
                sum(len(b) for b in store.iter_batches(128))
                times["reader"].append(time.perf_counter() - start)
    rate = {k: (store.n_rows if k in ("ours", "reader") else n) / min(v) for k, v in times.items()}
    print(
        f"d_in {args.d}, d_sae {args.d_sae}, {args.rows} rows float16, batch 128, {args.threads} torch thread(s), "
        f"{'cuda' if torch.cuda.is_available() else 'cpu'}; best of {args.repeats}; activations/s"
    )
    print(f"sae_lens.SAETrainer, frozen decoder, store reader (baseline): {rate['sae_lens']:10,.0f}")
    print(
        f"vla-steer finetune_encoder, store reader:                     {rate['ours']:10,.0f}   "
        f"ratio {rate['ours'] / rate['sae_lens']:.2f}x"
    )
    print(f"sae_lens.SAETrainer fed from memory (no reader):              {rate['sae_lens_in_memory']:10,.0f}")
    print(f"store reader alone (no training):                             {rate['reader']:10,.0f}")
    print(f"reader share of our step time:                                {rate['ours'] / rate['reader']:10.1%}")
    gflops = rate["ours"] * 8 * args.d * args.d_sae / 1e9
    print(f"GEMM rate of our loop (8 * d_in * d_sae FLOPs per activation): {gflops:10.1f} GFLOP/s")


if __name__ == "__main__":
    main()
