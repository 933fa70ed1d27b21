"""Latency of one closed-loop action from the tiny VLA, against one plain forward pass.

Baseline (named): one teacher-forced forward pass of the same model over the same prefix plus the
7 action positions (``TinyVLA.action_logits``, no cache): the cost of "running the model once".
Measured: ``predict_action`` as the closed loop calls it (image and state preprocessing, prefill,
then 6 single-token steps on the Llama KV cache, greedy over the 256 action bins, un-normalised),
and the same decode with the cache off (every step recomputes the sequence). Target: one action
<= 25 ms on one core. Timings are interleaved medians, so load changes hit every variant alike.

Run: ``python benchmarks/action_latency.py [--model DIR] [--repeats 200] [--threads 1]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from interp.models import checkpoint_path
from interp.models.tiny_vla import TinyVLA
from rollouts.env import TabletopEnv


def observation(image_size: int) -> tuple[dict, str]:
    env = TabletopEnv("open_drawer", "", image_size=image_size)
    obs, _ = env.reset(seed=0)
    instruction = env.instruction
    env.close()
    return obs, instruction


def variants(model: TinyVLA, obs: dict, instruction: str) -> dict:
    images = model.prepare_images([obs])
    states = model.prepare_states([obs])
    ids, mask = model.prepare_instructions([instruction])
    action_ids = torch.as_tensor(model.action_to_ids(model.predict_actions([obs], [instruction])))
    return {
        "plain forward (baseline)": lambda: model.action_logits(images, ids, mask, states, action_ids),
        "predict_action, KV cache": lambda: model.predict_action(obs, instruction),
        "predict_action, no cache": lambda: model.predict_actions([obs], [instruction], use_cache=False),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model", default=None, help="tiny VLA directory (default: the shipped checkpoint)")
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    model = TinyVLA.from_pretrained(args.model or checkpoint_path())
    obs, instruction = observation(model.config.image_size)
    runs = variants(model, obs, instruction)
    times: dict[str, list[float]] = {name: [] for name in runs}
    with torch.inference_mode():
        for _ in range(20):
            for run in runs.values():
                run()
        for _ in range(args.repeats):
            for name, run in runs.items():
                start = time.perf_counter()
                run()
                times[name].append(time.perf_counter() - start)
    print(
        f"torch {torch.__version__}, {args.threads} thread(s), median of {args.repeats} interleaved calls; "
        f"model d_model {model.config.d_model}, {model.config.n_layers} layers, "
        f"{model.config.n_image_tokens} image tokens"
    )
    base = statistics.median(times["plain forward (baseline)"])
    for name, values in times.items():
        median = statistics.median(values)
        print(f"{name:28s} {median * 1e3:7.2f} ms   {median / base:5.2f}x baseline")
    target = statistics.median(times["predict_action, KV cache"]) * 1e3
    print(f"one closed-loop action: {target:.2f} ms (target <= 25 ms): {'met' if target <= 25 else 'NOT met'}")


if __name__ == "__main__":
    main()
