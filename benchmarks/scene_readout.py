"""How well each model's perception places the scene's objects, on held-out demo frames.

Both policies train a scene head against the object state the demos' MuJoCo states record (issue
14's tiny pi0.5: a linear map of its knowledge expert's mean image token, a training-time loss
only; the tiny VLA: ``SceneHead``, an MLP over its image tokens and the robot state whose estimate
it feeds to its state token). Printed per scene variable: the root-mean-square error in the
variable's own units (metres for the gripper-relative positions ``*.rel_*``, radians / metres for
the joints) over random frames of the held-out demos, beside the variable's spread there. The
pi0.5's head reads a mean-pooled token linearly, so its error bounds what that readout gets, not
what the action expert could read through attention. A pi0.5 with the perception path (preset
``perceive``) adds a column for it: the estimate its prompt's state carries.

Run: ``python benchmarks/scene_readout.py PI05_DIR HELDOUT_DEMOS [--vla DIR] [--frames 384]``, e.g. after
``vla-steer collect --suite default --seed 5000 --episodes 2 --out heldout/`` (seeds the suite never uses).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from interp.models import checkpoint_path
from interp.models.tiny_pi05 import load_pi05, right_padded
from interp.models.tiny_vla import TinyVLA
from interp.models.train_pi05 import (
    ChunkBatches,
    ChunkFrames,
    batch_prompts,
    load_chunk_frames,
    scene_units,
)


def pi05_scene_errors(policy, data: ChunkFrames, frames: int, batch: int = 64) -> dict[str, np.ndarray]:
    """(frames, scene_dim) errors in native units of the pi0.5's scene head and, where it has one, of
    its perception path (whose estimate the prompt's state carries)."""
    batches, model = ChunkBatches(data, policy), policy.model
    spread = torch.as_tensor(scene_units(policy, data)[1], dtype=torch.float32)
    generator, errors = torch.Generator().manual_seed(0), {"pi0.5 head": []}
    with torch.no_grad():
        for _ in range(max(1, frames // batch)):
            sample = batches.sample(batch, generator)
            prompts, _ = batch_prompts(policy, sample)
            tokens, masks = right_padded([policy.tokenizer(p)["input_ids"] for p in prompts])
            images = torch.ones(sample["pixels"].shape[:2], dtype=torch.bool)
            embeds, pad, _ = model.embed_prefix(sample["pixels"], images, tokens, masks)
            estimate = model.scene_estimate(model.prefix_pass(embeds, pad).hidden, embeds.shape[1] - tokens.shape[1])
            errors["pi0.5 head"].append(((estimate - sample["scene"]) * spread).numpy())
            if model.scene_encoder is not None:
                perceived = model.perceive(sample["pixels"], sample["states"])
                errors.setdefault("pi0.5 perceive", []).append(((perceived - sample["scene"]) * spread).numpy())
    return {name: np.concatenate(rows) for name, rows in errors.items()}


def vla_scene_errors(model: TinyVLA, data: ChunkFrames, frames: int) -> np.ndarray:
    """(frames, scene_dim) errors of the tiny VLA's scene head in native units."""
    index = np.random.default_rng(0).choice(len(data.states), min(frames, len(data.states)), replace=False)
    observations = [
        {
            "agentview_image": data.images["agentview"][i].numpy(),
            "robot0_eye_in_hand_image": data.images["eye_in_hand"][i].numpy(),
            "robot_states": data.states[i],
        }
        for i in index
    ]
    stats = model.norm_stats
    with torch.no_grad():
        images, states = model.prepare_images(observations), model.prepare_states(observations)
        ids, mask = model.prepare_instructions([data.instructions[data.instruction_index[i]] for i in index])
        _, _, scene = model._prefix_parts(images, ids, mask, states)
    return scene.numpy() * stats.scene_std + stats.scene_mean - data.scene_state[index]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("pi05", help="tiny pi0.5 directory (vla-steer train-pi05 --out)")
    parser.add_argument("demos", help="held-out demo directory")
    parser.add_argument("--vla", default=None, help="tiny VLA directory (default: the shipped checkpoint)")
    parser.add_argument("--frames", type=int, default=384)
    args = parser.parse_args()
    torch.set_num_threads(1)
    policy = load_pi05(args.pi05).eval()
    data = load_chunk_frames(args.demos, policy.config.cameras, policy.config.chunk)
    vla = TinyVLA.from_pretrained(args.vla or checkpoint_path()).eval()
    if list(vla.norm_stats.scene_names) != list(data.scene_names):
        raise SystemExit(
            f"the tiny VLA's scene variables {vla.norm_stats.scene_names} are not the demos' {data.scene_names}"
        )
    errors = {**pi05_scene_errors(policy, data, args.frames), "tiny VLA head": vla_scene_errors(vla, data, args.frames)}
    rmse = {name: np.sqrt((e**2).mean(0)) for name, e in errors.items()}
    units = "its training demos'" if "scene_std" in policy.norm else "these frames' own (an older model: approximate)"
    print(
        f"{len(data.states)} held-out frames in {args.demos}; {args.frames} drawn; RMSE in native units; "
        f"the pi0.5's standardisation: {units}"
    )
    print(f"{'variable':18s} {'spread (std)':>12s}" + "".join(f" {name:>15s}" for name in rmse))
    for i, name in enumerate(data.scene_names):
        print(f"{name:18s} {data.scene_state[:, i].std():12.4f}" + "".join(f" {r[i]:15.4f}" for r in rmse.values()))


if __name__ == "__main__":
    main()
