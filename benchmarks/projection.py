"""Value-vector projection throughput: streamed top-k against a bare ``torch.matmul`` + ``topk``.

Baseline (named): ``torch.topk(torch.matmul(values, unembedding.T), k, dim=1)`` over the same
tensors in the same run, which materialises all N x vocab logits. Measured:
``interp.value_vectors.stream_topk`` (``batch_rows`` rows at a time, memory batch x vocab).
Target: streamed throughput >= 0.9x the baseline's.

Shapes: the tiny VLA (4 layers x 512 value vectors of width 128, vocabulary 1024), and one
synthetic OpenVLA-shaped layer (11008 value vectors of width 4096 against a 32064 x 4096
unembedding, ~1.4 GB fp32 for the baseline's logits). Peak memory is the process's peak RSS
growth during each variant (streamed runs first, so its peak is not hidden by the baseline's).
The 7B projection scales the measured per-layer time and the streamed working set to 32 layers.
Run: ``python benchmarks/projection.py [--skip-openvla] [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import resource
import time
from collections.abc import Callable
from typing import Any

import torch

from interp.value_vectors import default_batch_rows, stream_topk

GIB = 2**30
TOP_K = 10


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize()


def peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


class Timer:
    """Best wall and best process-CPU seconds of one variant (CPU time is what other processes on a
    shared machine disturb least), and its peak RSS growth over the RSS before its first run."""

    def __init__(self) -> None:
        self.wall = self.cpu = float("inf")
        self.peak: int | None = None
        self.result: Any = None

    def run(self, work: Callable[[], Any]) -> None:
        start_rss = rss_bytes()
        begin, begin_cpu = time.perf_counter(), time.process_time()
        self.result = work()
        self.wall, self.cpu = (
            min(self.wall, time.perf_counter() - begin),
            min(self.cpu, time.process_time() - begin_cpu),
        )
        if self.peak is None:
            self.peak = max(0, peak_rss_bytes() - start_rss)


@torch.no_grad()
def compare(name: str, n: int, width: int, vocab: int, repeats: int) -> dict[str, float]:
    generator = torch.Generator().manual_seed(0)
    # the value vectors as the model holds them: rows of down_proj.weight.T (a transposed view)
    values = torch.randn(width, n, generator=generator).T
    unembedding = torch.randn(vocab, width, generator=generator)
    streamed, bare = Timer(), Timer()
    for _ in range(repeats):  # interleaved; streamed first, so its peak RSS is not hidden by the baseline's
        streamed.run(lambda: stream_topk(values, unembedding, TOP_K))
        bare.run(lambda: torch.topk(values @ unembedding.T, TOP_K, dim=1))
    rows = min(default_batch_rows(vocab), n)
    print(f"{name}: {n} value vectors x width {width} against vocab {vocab}, top-{TOP_K}, batch {rows} rows")
    for label, timer in (("bare matmul + topk (baseline)", bare), ("streamed stream_topk", streamed)):
        print(
            f"  {label:<30} {timer.wall:8.3f} s wall ({n / timer.wall:9.0f} vectors/s)  {timer.cpu:8.3f} s CPU  "
            f"peak +{timer.peak / GIB:6.3f} GiB"
        )
    same = torch.equal(streamed.result[1], bare.result.indices)
    print(
        f"  throughput ratio streamed / baseline: {bare.wall / streamed.wall:.2f}x wall, "
        f"{bare.cpu / streamed.cpu:.2f}x CPU;  same top-k ids: {same}"
    )
    return {"streamed_s": streamed.wall, "streamed_mem": streamed.peak, "rows": rows}


def project_7b(
    result: dict[str, float], layers: int = 32, n: int = 11008, width: int = 4096, vocab: int = 32064
) -> None:
    logits = result["rows"] * vocab * 4
    outputs = layers * n * TOP_K * (4 + 8)  # fp32 logits + int64 ids kept for every neuron
    weights = vocab * width * 4 + n * width * 4  # the unembedding + one layer's values, fp32
    print(
        f"7B projection, {layers} layers streamed: ~{layers * result['streamed_s'] / 60:.1f} min on this machine; "
        f"working memory {(logits + outputs) / GIB:.2f} GiB "
        f"(logit batch {logits / GIB:.2f} + top-k {outputs / GIB:.2f}), "
        f"{(logits + outputs + weights) / GIB:.2f} GiB with the fp32 unembedding and one layer's values "
        f"(measured peak for one layer +{result['streamed_mem'] / GIB:.2f} GiB)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=20, help="Repeats of the small shape (the large runs once).")
    parser.add_argument("--skip-openvla", action="store_true")
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; best of repeats")
    compare("tiny VLA", 4 * 512, 128, 1024, args.repeats)
    if not args.skip_openvla:
        project_7b(compare("OpenVLA layer", 11008, 4096, 32064, 1))


if __name__ == "__main__":
    main()
