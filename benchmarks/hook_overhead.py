"""Capture-hook overhead on a forward pass, against the same forward pass with no hooks.

Baseline (named): ``adapter.forward(inputs)`` of the same model and inputs with no hooks, timed
interleaved with the hooked runs in the same process. Hooked: ``interp.hooks.capture`` of the
residual stream after every block, at every position, ``phase="every_step"`` (what activation
collection for SAEs runs). Also reported: a Häon-style neuron override in every layer. Target:
capture overhead <= 3 %.

Shapes: the tiny VLA's decoder (Llama, d_model 128, 4 layers, d_ffn 512, 30 positions) and a
larger one (d_model 512, 8 layers, d_ffn 2048, 128 positions).
Run: ``python benchmarks/hook_overhead.py [--repeats 300] [--threads 1]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from contextlib import nullcontext

import torch
from transformers import LlamaConfig, LlamaForCausalLM

from interp.adapters import HFCausalLMAdapter, ModelInputs
from interp.hooks import capture, override_neurons, sites

SHAPES = {
    "tiny-vla": dict(d_model=128, n_layers=4, d_ffn=512, positions=30, vocab=1024),
    "larger": dict(d_model=512, n_layers=8, d_ffn=2048, positions=128, vocab=4096),
}
#: The larger shape's forward is far slower; it runs this fraction of the repeats.
LARGER_REPEATS = 0.1


def build(d_model: int, n_layers: int, d_ffn: int, positions: int, vocab: int) -> tuple[HFCausalLMAdapter, ModelInputs]:
    torch.manual_seed(0)
    config = LlamaConfig(
        vocab_size=vocab,
        hidden_size=d_model,
        intermediate_size=d_ffn,
        num_hidden_layers=n_layers,
        num_attention_heads=4,
        num_key_value_heads=4,
        max_position_embeddings=512,
    )
    adapter = HFCausalLMAdapter(LlamaForCausalLM(config).eval())
    embeds = torch.randn(1, positions, d_model)
    ids = torch.zeros(1, positions, dtype=torch.long)
    return adapter, ModelInputs(embeds, torch.ones(1, positions, dtype=torch.long), ids, {})


def timed(run: Callable[[], object]) -> float:
    start = time.perf_counter()
    run()
    return time.perf_counter() - start


@torch.no_grad()
def overhead(adapter: HFCausalLMAdapter, inputs: ModelInputs, repeats: int) -> dict[str, float]:
    layers = list(range(adapter.n_layers))
    contexts = {
        "none": nullcontext,
        "capture": lambda: capture(adapter, sites("resid", layers), positions="all", phase="every_step"),
        "override": lambda: override_neurons(adapter, {layer: list(range(0, 40, 4)) for layer in layers}, 6.0),
    }
    times: dict[str, list[float]] = {name: [] for name in contexts}
    for _ in range(20):  # warm up
        adapter.forward(inputs)
    for _ in range(repeats):  # interleaved, so load changes hit every variant alike
        for name, make in contexts.items():
            with make() as cap:
                times[name].append(timed(lambda: adapter.forward(inputs)))
                if cap is not None and hasattr(cap, "clear"):
                    cap.clear()
    return {name: statistics.median(values) for name, values in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), median of interleaved forwards")
    for name, shape in SHAPES.items():
        adapter, inputs = build(**shape)
        repeats = args.repeats if name == "tiny-vla" else max(20, int(args.repeats * LARGER_REPEATS))
        medians = overhead(adapter, inputs, repeats)
        base = medians["none"]
        print(f"{name:<9} {shape}, {repeats} repeats: no hooks {base * 1e3:7.3f} ms (baseline)")
        for variant in ("capture", "override"):
            print(
                f"{'':<9} {variant:<8} {medians[variant] * 1e3:7.3f} ms   overhead {medians[variant] / base - 1:+6.1%}"
            )


if __name__ == "__main__":
    main()
