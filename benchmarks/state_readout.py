"""Is the state in the tiny pi0.5's prompt readable where the action expert reads it?

pi0.5 writes the normalised state into its prompt as 256-bin numbers; the tiny pi0.5's word-level
tokenizer gives every bin number a token of its own. The action expert reads the prefix only
through each layer's keys and values, linear maps of the knowledge expert's residual stream, so a
state value it could use must be (close to) linearly readable from the residual at some prefix
position. This script measures that readability, per layer, on held-out frames:

* for every robot state dimension d, a ridge probe from the residual at d's own bin token (the
  input embedding, then after each knowledge-expert layer) to the normalised value, fitted on the
  training demos' frames and scored (R^2) on held-out demos' frames; and the same probe at the
  prompt's last position (where the prefix ends: the bins and the images both reach it) and at the
  mean image token (images only: the prefix is causal and starts with them), the control;
* how ordered the bin numbers' input embeddings are: the mean cosine of neighbouring bins' rows
  against that of random pairs (a pretrained LM's number tokens are ordered; random rows are not).

The bin number itself, read linearly, is the ceiling: what the prompt carries before any embedding.
A value seen in training at a bin the held-out frames never show scores nothing unless the
embedding generalises across bins, which is the point: R^2 near 1 is a readable state, near 0 none.

Run: ``python benchmarks/state_readout.py PI05_DIR TRAIN_DEMOS HELDOUT_DEMOS [--frames 1536]``.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from interp.models.tiny_pi05 import load_pi05, right_padded
from interp.models.train_pi05 import (
    ChunkBatches,
    batch_prompts,
    load_chunk_frames,
    number_token_ids,
)

#: LIBERO's robot_states: gripper qpos (2), end-effector position (3) and quaternion (4)
STATE_NAMES = ("grip_l", "grip_r", "eef_x", "eef_y", "eef_z", "quat_w", "quat_x", "quat_y", "quat_z")


def prefix_residuals(policy, demos: str, frames: int, seed: int, batch: int = 64):
    """Residuals ``[layers + 1, N, n_state + 2, width]`` at the state bin tokens, the prompt's last
    position and the mean of the image tokens (embedding, then every knowledge-expert layer's output),
    the targets ``[N, n_state]`` (the normalised robot state; with the perception path, then the true scene
    in standardised units, which the bins after the robot's estimate), the prompt's bin numbers
    ``[N, n_state]`` and the targets' names."""
    data = load_chunk_frames(demos, policy.config.cameras, policy.config.chunk)
    batches, model = ChunkBatches(data, policy), policy.model
    layers = model.language_model.layers
    n_state = policy.config.state_dim + (policy.config.scene_dim if model.scene_encoder is not None else 0)
    close = policy.tokenizer(";")["input_ids"][-1]
    captured: list[torch.Tensor] = []
    hooks = [
        layer.register_forward_hook(lambda _m, _i, out: captured.append(out[0] if isinstance(out, tuple) else out))
        for layer in layers
    ]
    generator, rows, states, numbers = torch.Generator().manual_seed(seed), [], [], []
    try:
        with torch.no_grad():
            for _ in range(max(1, frames // batch)):
                sample = batches.sample(batch, generator)
                prompts, _ = batch_prompts(policy, sample)
                ids = [policy.tokenizer(p)["input_ids"] for p in prompts]
                tokens, masks = right_padded(ids)
                embeds, pad, _ = model.embed_prefix(
                    sample["pixels"], torch.ones(sample["pixels"].shape[:2], dtype=torch.bool), tokens, masks
                )
                captured.clear()
                model.prefix_pass(embeds, pad)
                n_image = embeds.shape[1] - tokens.shape[1]
                own = [_positions(row, close, n_state) for row in ids]
                numbers.append(
                    [
                        [int(policy.tokenizer.convert_ids_to_tokens(row[i])) for i in at[:-1]]
                        for row, at in zip(ids, own)
                    ]
                )
                positions = torch.tensor(own) + n_image
                stack = torch.stack([embeds, *captured[: len(layers)]])  # [L+1, B, P, w]
                index = positions[None, :, :, None].expand(stack.shape[0], -1, -1, stack.shape[-1])
                image_mean = stack[:, :, :n_image].mean(2, keepdim=True)
                rows.append(torch.cat([torch.gather(stack, 2, index), image_mean], 2))
                targets = (
                    [sample["states"], sample["scene"]] if n_state > policy.config.state_dim else [sample["states"]]
                )
                states.append(torch.cat(targets, 1))
    finally:
        for hook in hooks:
            hook.remove()
    names = [*STATE_NAMES, *data.scene_names][:n_state]
    bins = np.concatenate(numbers).astype(np.float64)
    return torch.cat(rows, 1).double().numpy(), torch.cat(states).double().numpy(), bins, names


def _positions(ids: list[int], close: int, n_state: int) -> list[int]:
    """The prompt's state bin tokens (the n_state before the last ';') and its last position."""
    end = len(ids) - 1 - ids[::-1].index(close)
    return [*range(end - n_state, end), len(ids) - 1]


def ridge_r2(
    train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray, alpha: float = 1.0
) -> float:
    """Held-out R^2 of a ridge regression (features standardised on the training rows)."""
    mean, std = train_x.mean(0), train_x.std(0) + 1e-8
    a, b = (train_x - mean) / std, (test_x - mean) / std
    a = np.hstack([a, np.ones((len(a), 1))])
    b = np.hstack([b, np.ones((len(b), 1))])
    weights = np.linalg.solve(a.T @ a + alpha * np.eye(a.shape[1]), a.T @ train_y)
    residual = ((b @ weights - test_y) ** 2).sum()
    return float(1.0 - residual / max(((test_y - test_y.mean()) ** 2).sum(), 1e-12))


def bin_order(policy) -> tuple[float, float]:
    """Mean cosine of neighbouring bin numbers' input embeddings, and of random pairs of them."""
    table = policy.model.language_model.embed_tokens.weight.detach().double()
    rows = torch.nn.functional.normalize(table[number_token_ids(policy.tokenizer)], dim=1)
    neighbours = (rows[1:] * rows[:-1]).sum(1).mean().item()
    perm = torch.randperm(len(rows), generator=torch.Generator().manual_seed(0))
    return neighbours, (rows * rows[perm]).sum(1).mean().item()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("pi05", help="tiny pi0.5 directory (vla-steer train-pi05 --out)")
    parser.add_argument("train_demos", help="the demos it trained on (the probes are fitted there)")
    parser.add_argument("heldout", help="held-out demos (the probes are scored there)")
    parser.add_argument("--frames", type=int, default=1536)
    args = parser.parse_args()
    torch.set_num_threads(1)
    policy = load_pi05(args.pi05).eval()
    fit_x, fit_y, fit_bins, names = prefix_residuals(policy, args.train_demos, args.frames, seed=0)
    test_x, test_y, test_bins, _ = prefix_residuals(policy, args.heldout, args.frames // 3, seed=1)
    neighbours, random_pairs = bin_order(policy)
    print(
        f"{args.pi05}: bin-number embeddings, mean cosine of neighbours {neighbours:.3f}, of random pairs "
        f"{random_pairs:.3f}; {len(fit_y)} fit frames, {len(test_y)} held-out; held-out R^2 of a ridge probe"
    )
    layers = ["embed"] + [f"L{i + 1}" for i in range(fit_x.shape[0] - 1)]
    print(f"{'state dim':18s} {'at':5s}" + "".join(f" {name:>7s}" for name in layers))
    for d in range(fit_y.shape[1]):
        if test_y[:, d].std() < 1e-6:
            print(f"{names[d]:18s} constant on these frames")
            continue
        for where, position in (("own", d), ("last", fit_x.shape[2] - 2), ("image", fit_x.shape[2] - 1)):
            scores = [
                ridge_r2(fit_x[k, :, position], fit_y[:, d], test_x[k, :, position], test_y[:, d])
                for k in range(fit_x.shape[0])
            ]
            print(f"{names[d]:18s} {where:5s}" + "".join(f" {s:7.3f}" for s in scores))
        ceiling = ridge_r2(fit_bins[:, d : d + 1], fit_y[:, d], test_bins[:, d : d + 1], test_y[:, d], alpha=1e-6)
        print(f"{names[d]:18s} {'bin':5s} {ceiling:7.3f}   (the bin number itself: what the channel could carry)")


if __name__ == "__main__":
    main()
