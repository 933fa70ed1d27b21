"""ActivationStore reader throughput and peak memory.

Baseline (named, same run, same file): a contiguous h5py slice read of the whole dataset in
4 MiB slices, nothing else done with the rows. The shuffled reader does more (block shuffle,
mixing buffer, NaN/Inf check, gather, cast to float32 tensors), so the ratio says what the
shuffling costs. Both read a file the page cache holds (it was just written): this measures the
reader's CPU cost, not the disk.

Memory: one epoch of shuffled batches in a fresh process per store size; the peak RSS above the
process's baseline (imports done) should stay flat as the store grows.

Run: `python benchmarks/activation_reader.py [--d 2048] [--mb 256 1024] [--batch 4096]`.
The stores are written to a temp directory and deleted afterwards.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from interp.activations import ActivationStore, ActivationWriter, StoreSpec


def write_store(path: Path, rows: int, d: int) -> None:
    spec = StoreSpec(d, "float16", "bench", 0, "bench", "all")
    rng = np.random.default_rng(0)
    block = rng.standard_normal((8192, d)).astype(np.float16)
    with ActivationWriter(path, spec, overwrite=True) as w:
        for start in range(0, rows, len(block)):
            n = min(len(block), rows - start)
            w.append(block[:n], episode=start // len(block), step=0)


def contiguous_rows_per_s(path: Path) -> float:
    import h5py

    with h5py.File(path, "r") as f:
        ds = f["activations"]
        step = max(1, (4 << 20) // (ds.shape[1] * ds.dtype.itemsize))
        start = time.perf_counter()
        for s in range(0, ds.shape[0], step):
            ds[s : s + step]
        return ds.shape[0] / (time.perf_counter() - start)


def reader_rows_per_s(path: Path, batch: int, shuffle: bool, dtype: torch.dtype = torch.float32) -> float:
    with ActivationStore(path) as store:
        start = time.perf_counter()
        n = sum(len(b) for b in store.iter_batches(batch, shuffle=shuffle, dtype=dtype))
        return n / (time.perf_counter() - start)


def peak_rss_child(path: str, batch: int) -> None:
    """In a fresh process: RSS after imports, then peak RSS over one shuffled epoch (MiB)."""
    import resource

    def rss_mb() -> float:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024

    with ActivationStore(path) as store:
        base = rss_mb()
        rows = sum(len(b) for b in store.iter_batches(batch))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"rows": rows, "baseline_mb": base, "peak_mb": peak}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--d", type=int, default=2048)
    parser.add_argument("--mb", type=int, nargs="+", default=[256, 1024], help="store sizes (MiB), <= 2048")
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (2 shared cores here: 1)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.child:
        return peak_rss_child(args.child, args.batch)
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
        results = []
        for mb in args.mb:
            rows = (mb << 20) // (args.d * 2)
            path = Path(tmp) / f"store_{mb}mb.h5"
            write_store(path, rows, args.d)
            contiguous = max(contiguous_rows_per_s(path) for _ in range(args.repeats))
            shuffled = max(reader_rows_per_s(path, args.batch, True) for _ in range(args.repeats))
            ordered = max(reader_rows_per_s(path, args.batch, False) for _ in range(args.repeats))
            raw = max(reader_rows_per_s(path, args.batch, True, torch.float16) for _ in range(args.repeats))
            child = subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--child",
                    str(path),
                    "--batch",
                    str(args.batch),
                    "--threads",
                    str(args.threads),
                ],
                capture_output=True,
                text=True,
                check=True,
            )
            results.append(
                (mb, rows, contiguous, shuffled, ordered, raw, json.loads(child.stdout.strip().splitlines()[-1]))
            )
            path.unlink()
    row_mb = args.d * 2 / 2**20
    print(f"d={args.d} float16, batch {args.batch}, {args.threads} torch thread(s); rows/s; best of {args.repeats}")
    for mb, rows, contiguous, shuffled, ordered, raw, mem in results:
        print(f"store {mb:5d} MiB ({rows} rows)")
        print(
            f"  contiguous h5py slice read (baseline): {contiguous:12,.0f} rows/s "
            f"({contiguous * row_mb / 1024:.2f} GiB/s)"
        )
        print(f"  reader, shuffled (float32 tensors):    {shuffled:12,.0f} rows/s   ratio {shuffled / contiguous:.2f}")
        print(f"  reader, file order (float32 tensors):  {ordered:12,.0f} rows/s   ratio {ordered / contiguous:.2f}")
        print(f"  reader, shuffled, float16 (no cast):   {raw:12,.0f} rows/s   ratio {raw / contiguous:.2f}")
        print(
            f"  peak RSS over one shuffled epoch:      {mem['peak_mb'] - mem['baseline_mb']:8.1f} MiB above "
            f"baseline ({mem['peak_mb']:.0f} MiB total)"
        )


if __name__ == "__main__":
    main()
