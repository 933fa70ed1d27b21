"""Two-stage training of the tiny VLA, as real VLAs are built.

(a) :func:`pretrain_base_lm`: language-model pretraining of the Llama decoder alone on the
    generated corpus; saved as the "base LM" (plain HF LlamaForCausalLM dir + tokenizer + marker).
(b) :func:`train_policy`: VLA fine-tuning from the base LM on every demo file of a directory
    (frames -> 7 action tokens, cross-entropy on the action tokens, optional co-training of the
    language loss). This is the single entry point of ``vla-steer train-policy``.

Resumable: every ``checkpoint_every`` steps the full model, the AdamW state (as safetensors
tensors) and the sampler's RNG state go to ``out/checkpoint/``; running ``train_policy`` again on
the same ``out`` continues from there. No pickles anywhere.

Deterministic whatever else the machine runs: the torch thread count is fixed before the first
step (``threads=0`` resolves once to :func:`vla_steer.threads.auto_threads`), OpenMP's and MKL's
load-based thread adjustment is off while training (:func:`vla_steer.threads.cpu_settings`), and the
count is recorded in the checkpoint and the provenance. A resumed run uses the checkpoint's count:
the kernels' work split, and so the floating-point sums, depend on it, so a changed count would give
other weights.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from interp.hf_compat import call_forward
from interp.models.corpus import build_corpus
from interp.models.io import MARKER_FILE, read_json, read_marker
from interp.models.tiny_vla import (
    CAMERA_DEMO_KEYS,
    NormStats,
    TinyVLA,
    TinyVLAConfig,
    load_base_lm,
    save_base_lm,
)
from interp.models.tokenizer import EOS, train_tokenizer
from rollouts.datasets import demo_files as dataset_sources
from rollouts.datasets import open_demos
from rollouts.demo_schema import ROBOT_JOINT_PREFIXES
from vla_steer.errors import ModelError, UnknownNameError, VlaSteerError
from vla_steer.files import atomic_path, file_sha256, write_json_atomic
from vla_steer.threads import cpu_settings, resolve_threads

CHECKPOINT_DIR = "checkpoint"
BASE_LM_DIR = "base_lm"
OPTIMIZER_FILE = "optimizer.safetensors"
TRAINER_STATE_FILE = "trainer_state.json"


# ---- presets ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Preset:
    """Every size and schedule knob of both stages."""

    name: str
    # decoder and encoders
    d_model: int = 128
    n_layers: int = 4
    n_heads: int = 4
    d_ffn: int = 512
    cameras: tuple[str, ...] = ("agentview", "eye_in_hand")
    image_encoder: str = "keypoints"
    image_tokens: tuple[int, ...] = (12, 6)
    patch_size: int = 4
    encoder_channels: tuple[int, ...] = (32, 64)
    # corpus and language pretraining
    corpus_sentences: int = 20_000
    pretrain_steps: int = 400
    pretrain_batch: int = 64
    pretrain_block: int = 32
    pretrain_lr: float = 2e-3
    # policy fine-tuning
    steps: int = 3000
    batch_size: int = 32
    lr: float = 1e-3
    min_lr_ratio: float = 0.05
    warmup: int = 100
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    bin_sigma: float = 2.0  # Gaussian soft targets over neighbouring bins (0 = one-hot)
    drop_noops: bool = True  # drop idle frames (OpenVLA's LIBERO no-op filter), see noop_mask
    switch_weight: float = 4.0  # extra sampling weight of frames where the gripper command changes
    # action dims binned over the whole [-1, 1] rather than the demos' q01/q99: the translation, so
    # the "quickly" demos, many of whose frames lie beyond q99, are not capped below their speed
    full_range_action_dims: tuple[int, ...] = (0, 1, 2)
    scene_weight: float = 1.0  # weight of the scene-state loss of the perception head (0 = no head)
    lm_every: int = 8  # co-train the language loss every k steps (0 = never)
    lm_batch: int = 32
    checkpoint_every: int = 500
    threads: int = 0  # torch threads, fixed for the run (0 = auto, resolved once)

    def model_config(self, vocab_size: int, image_size: int, scene_dim: int = 0) -> TinyVLAConfig:
        return TinyVLAConfig(
            vocab_size=vocab_size,
            scene_dim=scene_dim if self.scene_weight > 0 else 0,
            d_model=self.d_model,
            n_layers=self.n_layers,
            n_heads=self.n_heads,
            n_kv_heads=self.n_heads,
            d_ffn=self.d_ffn,
            image_size=image_size,
            cameras=self.cameras,
            image_encoder=self.image_encoder,
            image_tokens=self.image_tokens,
            patch_size=self.patch_size,
            encoder_channels=self.encoder_channels,
        )


PRESETS: dict[str, Preset] = {
    # Tests: small enough to train from scratch on a few short demos within a test's time.
    "micro": Preset(
        "micro",
        d_model=64,
        n_layers=2,
        n_heads=2,
        d_ffn=128,
        cameras=("agentview",),
        image_tokens=(4,),
        encoder_channels=(16, 32),
        corpus_sentences=2_000,
        pretrain_steps=40,
        pretrain_batch=32,
        pretrain_block=24,
        steps=150,
        batch_size=32,
        lr=2e-3,
        warmup=20,
        lm_every=0,
        checkpoint_every=50,
    ),
    # The shipped policy: sized to train on a 2-core CPU in 15 minutes, pretraining included.
    "default": Preset("default"),
}


def get_preset(preset: str | Preset) -> Preset:
    if isinstance(preset, Preset):
        return preset
    if preset not in PRESETS:
        raise UnknownNameError("preset", preset, sorted(PRESETS))
    return PRESETS[preset]


@contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Seed torch's global RNG for the body only (module init uses it) and restore it after."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


class ThreadCountWarning(UserWarning):
    """A resumed run keeps the checkpoint's thread count, not the one asked for."""


def _command_line() -> str:
    return " ".join(shlex.quote(a) for a in [Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv else ""


def _lr_lambda(preset: Preset, total: int) -> Callable[[int], float]:
    """Linear warmup, then cosine decay to ``min_lr_ratio`` of the peak."""

    def factor(step: int) -> float:
        if step < preset.warmup:
            return (step + 1) / preset.warmup
        progress = min(1.0, (step - preset.warmup) / max(1, total - preset.warmup))
        return preset.min_lr_ratio + (1 - preset.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    return factor


def _make_optimizer(model: nn.Module, lr: float, weight_decay: float) -> torch.optim.AdamW:
    decay = [p for p in model.parameters() if p.requires_grad and p.ndim >= 2]
    no_decay = [p for p in model.parameters() if p.requires_grad and p.ndim < 2]
    return torch.optim.AdamW(
        [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=lr,
        betas=(0.9, 0.95),
    )


def _progress(total: int, initial: int, desc: str, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="step", disable=quiet, dynamic_ncols=True)


# ---- (a) language pretraining -------------------------------------------------------------------
class TextBlocks:
    """The corpus as one stream ``<s> sentence </s> <s> ...`` cut into random fixed-length blocks."""

    def __init__(self, sentences: Sequence[str], tokenizer: Any, block: int):
        eos = tokenizer.convert_tokens_to_ids(EOS)
        ids: list[int] = []
        for batch_start in range(0, len(sentences), 4096):
            for enc in tokenizer(list(sentences[batch_start : batch_start + 4096]))["input_ids"]:
                ids.extend(enc + [eos])
        self.stream = torch.tensor(ids, dtype=torch.long)
        self.block = block

    def sample(self, batch: int, generator: torch.Generator) -> torch.Tensor:
        starts = torch.randint(0, len(self.stream) - self.block, (batch,), generator=generator)
        return torch.stack([self.stream[s : s + self.block] for s in starts.tolist()])


def lm_loss(language_model: nn.Module, ids: torch.Tensor) -> torch.Tensor:
    logits = call_forward(language_model, input_ids=ids[:, :-1]).logits  # keywords checked: interp.hf_compat
    return F.cross_entropy(logits.reshape(-1, logits.shape[-1]), ids[:, 1:].reshape(-1))


def pretrain_base_lm(
    corpus: Sequence[str] | None,
    preset: str | Preset,
    seed: int,
    out: str | Path,
    quiet: bool = False,
    image_size: int = 64,
    threads: int | None = None,
) -> Path:
    """Train a tokenizer and the Llama decoder on ``corpus`` (None: generate it from ``seed``);
    save the base LM to ``out`` and return ``out``. ``threads`` (None: the preset's) is fixed
    for the whole stage and recorded in the provenance."""
    preset, out = get_preset(preset), Path(out)
    sentences = list(corpus) if corpus is not None else build_corpus(seed, preset.corpus_sentences)
    with cpu_settings(preset.threads if threads is None else threads) as threads:
        tokenizer = train_tokenizer(sentences)
        config = preset.model_config(len(tokenizer), image_size)
        from transformers import LlamaForCausalLM

        with seeded(seed):
            model = LlamaForCausalLM(config.llama_config())
        blocks = TextBlocks(sentences, tokenizer, preset.pretrain_block)
        gen = torch.Generator().manual_seed(seed)
        opt = _make_optimizer(model, preset.pretrain_lr, preset.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, _lr_lambda(replace(preset, warmup=max(1, preset.pretrain_steps // 10)), preset.pretrain_steps)
        )
        start, losses = time.time(), []
        model.train()
        with _progress(preset.pretrain_steps, 0, "pretrain base LM", quiet) as bar:
            for _ in range(preset.pretrain_steps):
                loss = lm_loss(model, blocks.sample(preset.pretrain_batch, gen))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(model.parameters(), preset.grad_clip)
                opt.step()
                sched.step()
                losses.append(loss.item())
                bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
                bar.update()
    provenance = {
        "command": _command_line(),
        "stage": "pretrain_base_lm",
        "preset": asdict(preset),
        "threads": threads,
        "seed": seed,
        "corpus": {"generated": corpus is None, "seed": seed, "sentences": len(sentences)},
        "final_loss": float(np.mean(losses[-20:])),
        "seconds": round(time.time() - start, 1),
    }
    return save_base_lm(model.eval(), tokenizer, out, provenance)


# ---- (b) policy fine-tuning ---------------------------------------------------------------------
@dataclass
class DemoFrames:
    """Every frame of every demo file in a directory, in memory (uint8 images)."""

    images: dict[str, torch.Tensor]  # camera -> (N, H, W, 3) uint8
    states: np.ndarray  # (N, 9) float64 robot_states
    actions: np.ndarray  # (N, 7)
    instruction_index: np.ndarray  # (N,) index into instructions
    gripper_switch: np.ndarray  # (N,) bool: the gripper command differs from the previous frame's
    instructions: list[str]
    files: list[dict[str, Any]]  # provenance: name, sha256, demos, frames
    scene_state: np.ndarray | None = None  # (N, K) object state from the demos' MuJoCo states
    scene_names: list[str] = field(default_factory=list)

    @property
    def image_size(self) -> int:
        return int(next(iter(self.images.values())).shape[1])

    def __len__(self) -> int:
        return len(self.actions)


def demo_files(demos_dir: Path) -> list[Path]:
    """The directory's ``*.hdf5`` files, else its LeRobotDataset v3 datasets (or the one it is)."""
    if not demos_dir.is_dir():
        raise VlaSteerError(f"demo directory not found: {demos_dir}")
    files = sorted(demos_dir.glob("*.hdf5"))
    if not files:
        return dataset_sources(demos_dir)  # raises DatasetError naming the directory when it holds neither
    return files


def noop_mask(actions: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """True for frames to keep: all but the no-op frames.

    A no-op moves nothing (translation and rotation ~0) and repeats the previous gripper command,
    e.g. the expert waiting for its fingers to settle. After the first such frame the observations
    repeat exactly, so a greedy Markov policy that learned "wait here" never leaves: OpenVLA drops
    these frames from LIBERO for the same reason. The frame that changes the gripper stays.
    """
    still = np.abs(actions[:, :6]).max(axis=1) < eps
    same_grip = np.concatenate([[False], actions[1:, 6] == actions[:-1, 6]])
    return ~(still & same_grip)


class SceneReader:
    """The scene's object state at every frame of LIBERO-style demos, for the scene head.

    For every joint that is not the robot's: its value (slide and hinge joints) and the position
    of the body it moves *relative to the end effector* (free bodies: that position only). The
    MJCF comes from the demo's ``model_file`` and the poses from its ``states`` rows
    ``[time, qpos, qvel]``, through MuJoCo's forward kinematics. Relative positions are what the
    policy needs (move by "bowl minus gripper") and what the wrist camera sees directly.
    """

    def __init__(self) -> None:
        self._models: dict[int, Any] = {}

    def names(self, model_xml: str) -> list[str]:
        return self._layout(model_xml)[1]

    def _layout(self, model_xml: str) -> tuple[Any, list[str], list[tuple[str, int]]]:
        key = hash(model_xml)
        if key not in self._models:
            os.environ.setdefault("MUJOCO_GL", "egl")  # as rollouts.env: the first import picks the GL backend
            import mujoco

            model = mujoco.MjModel.from_xml_string(model_xml)
            names, parts = [], []
            for j in range(model.njnt):
                joint = model.joint(j)
                if joint.name.startswith(ROBOT_JOINT_PREFIXES):
                    continue
                body = int(model.jnt_bodyid[j])
                if int(model.jnt_type[j]) in (int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE)):
                    names.append(joint.name)
                    parts.append(("value", int(model.jnt_qposadr[j])))
                elif int(model.jnt_type[j]) != int(mujoco.mjtJoint.mjJNT_FREE):
                    continue  # ball joints: not in the embedded scene
                names += [f"{model.body(body).name}.rel_{axis}" for axis in "xyz"]
                parts.append(("body", body))
            self._models[key] = (model, names, parts)
        return self._models[key]

    def read(self, model_xml: str, states: np.ndarray, eef_pos: np.ndarray) -> np.ndarray:
        """(T, len(names)) object state for ``states`` (T, 1+nq+nv) and end-effector positions (T, 3)."""
        import mujoco

        model, names, parts = self._layout(model_xml)
        data = mujoco.MjData(model)
        out = np.empty((len(states), len(names)))
        for t, row in enumerate(states):
            data.qpos[:] = row[1 : 1 + model.nq]
            mujoco.mj_kinematics(model, data)
            values: list[float] = []
            for kind, index in parts:
                if kind == "value":
                    values.append(float(data.qpos[index]))
                else:
                    values.extend(data.xpos[index] - eef_pos[t])
            out[t] = values
        return out


class KeptFrames:
    """The frames a trainer keeps, gathered demo by demo (:meth:`add`): each camera's upright images,
    the robot states, the index of the demo's instruction and, while every demo's scene has the same
    object joints, the scene head's targets (:class:`SceneReader`). Both trainers read demos through it."""

    def __init__(self, cameras: Sequence[str]):
        self.cameras = tuple(cameras)
        self.images: dict[str, list[np.ndarray]] = {cam: [] for cam in self.cameras}
        self.states: list[np.ndarray] = []
        self.index: list[np.ndarray] = []
        self.instructions: list[str] = []
        self.scene: list[np.ndarray] = []
        self.scene_names: list[str] | None = None
        self.reader = SceneReader()

    def add(self, demo: Any, keep: np.ndarray) -> None:
        """The frames of ``demo`` (a :class:`rollouts.datasets.Demo`) where ``keep`` (T,) is True."""
        if demo.instruction not in self.instructions:
            self.instructions.append(demo.instruction)
        for cam in self.cameras:
            self.images[cam].append(demo.images(CAMERA_DEMO_KEYS[cam], upright=True)[keep])
        robot = demo.robot_states[keep]
        self.states.append(robot)
        self.index.append(np.full(int(keep.sum()), self.instructions.index(demo.instruction)))
        names = _scene_names(self.reader, demo.model_file)
        if names and self.scene_names in (None, names):
            self.scene_names = names
            self.scene.append(self.reader.read(demo.model_file, demo.states[keep], robot[:, 2:5]))
        else:
            self.scene_names = []  # scenes differ or have no model: no scene targets

    def stacked_images(self) -> dict[str, torch.Tensor]:
        """camera -> (N, H, W, 3) uint8 of every kept frame."""
        return {cam: torch.from_numpy(np.concatenate(v)) for cam, v in self.images.items()}

    def scene_state(self) -> np.ndarray | None:
        """(N, K) scene targets of every kept frame; None when some demo's scene gave none or differed."""
        return np.concatenate(self.scene) if self.scene_names else None


def load_demo_frames(demos_dir: str | Path, cameras: Sequence[str], drop_noops: bool = True) -> DemoFrames:
    """Read all frames of all ``*.hdf5`` files in ``demos_dir`` (LIBERO schema), optionally
    without the no-op frames (:func:`noop_mask`), and never the recovery pushes (their actions
    are not the expert's; the frames after them, where the expert corrects, are kept)."""
    demos_dir = Path(demos_dir)
    kept, actions, switches, files = KeptFrames(cameras), [], [], []
    for path in demo_files(demos_dir):
        frames = dropped = 0
        with open_demos(path) as demo_file:
            for demo in demo_file:
                acts = demo.actions
                keep = noop_mask(acts) if drop_noops else np.ones(len(acts), dtype=bool)
                keep &= ~demo.perturbed
                kept.add(demo, keep)
                actions.append(acts[keep])
                switches.append(np.concatenate([[False], acts[keep][1:, 6] != acts[keep][:-1, 6]]))
                frames += int(keep.sum())
                dropped += int((~keep).sum())
            files.append(
                {
                    "file": path.name,
                    "sha256": file_sha256(path),
                    "demos": len(demo_file),
                    "frames": frames,
                    "noop_frames_dropped": dropped,
                }
            )
    stacked = kept.stacked_images()
    sizes = {tuple(v.shape[1:3]) for v in stacked.values()}
    if len(sizes) != 1 or len(next(iter(sizes))) != 2 or next(iter(sizes))[0] != next(iter(sizes))[1]:
        raise VlaSteerError(f"{demos_dir}: demo images must be square and share one size; got {sorted(sizes)}")
    return DemoFrames(
        stacked,
        np.concatenate(kept.states),
        np.concatenate(actions),
        np.concatenate(kept.index),
        np.concatenate(switches),
        kept.instructions,
        files,
        kept.scene_state(),
        list(kept.scene_names or []),
    )


def _scene_names(reader: SceneReader, model_xml: str | None) -> list[str]:
    if not model_xml:
        return []
    try:
        return reader.names(model_xml)
    except Exception:  # noqa: BLE001 - an unparsable scene only disables the scene head
        return []


class PolicyBatches:
    """Samples training batches: images to float, states standardised, actions to token ids."""

    def __init__(self, data: DemoFrames, model: TinyVLA, switch_weight: float = 0.0):
        self.data, self.model = data, model
        # Gripper switches are one frame per grasp, yet a missed one stalls the whole episode.
        self.weights = torch.as_tensor(1.0 + switch_weight * data.gripper_switch, dtype=torch.float64)
        self.states = torch.as_tensor(model.norm_stats.normalize_state(data.states), dtype=torch.float32)
        self.action_ids = torch.as_tensor(model.action_to_ids(data.actions), dtype=torch.long)
        self.instr_ids, self.instr_mask = model.prepare_instructions(data.instructions)
        self.instr_index = torch.as_tensor(data.instruction_index, dtype=torch.long)
        self.scene = None
        if data.scene_state is not None and model.scene_head is not None:
            self.scene = torch.as_tensor(model.norm_stats.normalize_scene(data.scene_state), dtype=torch.float32)

    def sample(self, batch: int, generator: torch.Generator) -> dict[str, Any]:
        idx = torch.multinomial(self.weights, batch, replacement=True, generator=generator)
        rows = self.instr_index[idx]
        ids, mask = self.instr_ids[rows], self.instr_mask[rows]
        width = int(mask.sum(dim=1).max())  # drop pad columns no row of this batch needs
        images = {cam: frames[idx].permute(0, 3, 1, 2).float().div_(255.0) for cam, frames in self.data.images.items()}
        batch = {
            "images": images,
            "instr_ids": ids[:, :width],
            "instr_mask": mask[:, :width],
            "states": self.states[idx],
            "action_ids": self.action_ids[idx],
        }
        if self.scene is not None:
            batch["scene"] = self.scene[idx]
        return batch


def soft_bin_targets(action_ids: torch.Tensor, first_id: int, n_bins: int, sigma: float) -> torch.Tensor:
    """(B,7) ids -> (B,7,n_bins) Gaussian-smoothed target distributions over the action bins.

    Neighbouring bins are nearby values, so smoothing hands the classifier the ordinal structure a
    one-hot target hides, which speeds learning up a lot on a small budget."""
    bins = (action_ids - first_id).float()[..., None]
    grid = torch.arange(n_bins, dtype=torch.float32)
    weights = torch.exp(-0.5 * ((grid - bins) / sigma) ** 2)
    return weights / weights.sum(dim=-1, keepdim=True)


def action_loss(model: TinyVLA, batch: dict[str, Any], sigma: float, scene_weight: float = 0.0) -> torch.Tensor:
    """Cross-entropy on the 7 action tokens (+ ``scene_weight`` x the scene-state MSE when available)."""
    args = (batch["images"], batch["instr_ids"], batch["instr_mask"], batch["states"], batch["action_ids"])
    logits, scene = model.action_logits(*args, with_scene=True)
    targets = batch["action_ids"]
    if sigma <= 0:
        loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), targets.reshape(-1))
    else:
        first = model.bins.first_id
        # Full-vocabulary log-softmax (the text ids get pushed down too), soft targets on the bins.
        logp = F.log_softmax(logits, dim=-1)[..., first:]
        soft = soft_bin_targets(targets, first, model.config.n_bins, sigma)
        loss = -(soft * logp).sum(dim=-1).mean()
    if scene is not None and scene_weight > 0 and "scene" in batch:
        loss = loss + scene_weight * F.mse_loss(scene, batch["scene"])
    return loss


@dataclass
class TrainResult:
    out: Path
    steps: int
    final_loss: float
    seconds: float
    losses: list[float] = field(default_factory=list)
    threads: int = 0  # the torch thread count every step ran with


def train_policy(
    demos_dir: str | Path,
    out: str | Path,
    preset: str | Preset = "default",
    seed: int = 0,
    base_lm: str | Path | None = None,
    quiet: bool = False,
) -> TrainResult:
    """Fine-tune the tiny VLA on every demo file in ``demos_dir``; save it to ``out``.

    Starts from ``base_lm`` (pretrained first into ``out/base_lm`` when not given); continues from
    ``out/checkpoint`` when one exists, with the thread count that checkpoint recorded (a
    :class:`ThreadCountWarning` says so when ``preset.threads`` asks for another).
    """
    preset, out, demos_dir = get_preset(preset), Path(out), Path(demos_dir)
    started = time.time()
    with cpu_settings(run_threads(out, preset)) as threads:
        data = load_demo_frames(demos_dir, preset.cameras, preset.drop_noops)
        if base_lm is None:
            base_lm = _ensure_base_lm(out / BASE_LM_DIR, preset, seed, quiet, data.image_size, threads)
        model, opt, step, gen, losses = _start_or_resume(out, data, preset, seed, Path(base_lm))
        losses = _fit(model, opt, data, preset, seed, step, gen, losses, out, Path(base_lm), quiet, threads)
    seconds = time.time() - started
    model.save_pretrained(
        out, _policy_provenance(preset, seed, data, Path(base_lm), losses, seconds, demos_dir, threads)
    )
    return TrainResult(out, preset.steps, float(np.mean(losses[-50:])), seconds, losses, threads)


def run_threads(out: str | Path, preset: Preset) -> int:
    """The thread count a run in ``out`` trains with: the checkpoint's, when it recorded one (the
    numbers depend on it), else ``preset.threads`` resolved (0: :func:`vla_steer.threads.auto_threads`)."""
    state_file = Path(out) / CHECKPOINT_DIR / TRAINER_STATE_FILE
    wanted = resolve_threads(preset.threads)
    if not state_file.is_file():
        return wanted
    recorded = read_json(state_file, "trainer state").get("threads")
    if recorded is None:
        warnings.warn(
            f"{state_file} records no thread count (made before counts were recorded): resuming with "
            f"{wanted}; the result may differ slightly from an uninterrupted run",
            ThreadCountWarning,
            stacklevel=3,
        )
        return wanted
    if not isinstance(recorded, int) or recorded < 1:
        raise ModelError(f"{state_file}: 'threads' must be a positive integer, got {recorded!r}")
    if preset.threads and preset.threads != recorded:
        warnings.warn(
            f"resuming {state_file.parent} with its recorded {recorded} torch threads, not the "
            f"{preset.threads} asked for (a changed count changes the numbers); remove "
            f"{state_file.parent} to start over with {preset.threads}",
            ThreadCountWarning,
            stacklevel=3,
        )
    return recorded


def _ensure_base_lm(path: Path, preset: Preset, seed: int, quiet: bool, image_size: int, threads: int) -> Path:
    if (path / MARKER_FILE).is_file() and read_marker(path)["kind"] == "base_lm":
        return path  # resumed run: keep the one already trained
    return pretrain_base_lm(None, preset, seed, path, quiet=quiet, image_size=image_size, threads=threads)


def _new_model(data: DemoFrames, preset: Preset, seed: int, base_lm: Path) -> TinyVLA:
    language_model, tokenizer = load_base_lm(base_lm)
    scene_dim = len(data.scene_names) if data.scene_state is not None and preset.scene_weight > 0 else 0
    config = preset.model_config(len(tokenizer), data.image_size, scene_dim)
    lm_cfg = language_model.config
    if (lm_cfg.hidden_size, lm_cfg.num_hidden_layers, lm_cfg.intermediate_size) != (
        config.d_model,
        config.n_layers,
        config.d_ffn,
    ):
        raise ModelError(
            f"{base_lm / 'config.json'}: base LM sizes (d {lm_cfg.hidden_size}, layers "
            f"{lm_cfg.num_hidden_layers}, ffn {lm_cfg.intermediate_size}) differ from preset "
            f"{preset.name!r} (d {config.d_model}, layers {config.n_layers}, ffn {config.d_ffn})"
        )
    stats = NormStats.from_arrays(
        data.actions, data.states, source={"files": data.files}, full_range_dims=preset.full_range_action_dims
    )
    if scene_dim:
        stats = stats.with_scene(data.scene_names, data.scene_state)
    with seeded(seed + 1):
        return TinyVLA(config, tokenizer, stats, language_model=language_model)


def _start_or_resume(out: Path, data: DemoFrames, preset: Preset, seed: int, base_lm: Path):
    ckpt = out / CHECKPOINT_DIR
    gen = torch.Generator().manual_seed(seed + 2)
    if (ckpt / TRAINER_STATE_FILE).is_file():
        state = read_json(ckpt / TRAINER_STATE_FILE, "trainer state")
        # Compare as JSON (the saved preset's tuples come back as lists), minus the thread count
        # asked for: a resumed run keeps the checkpoint's recorded count (see run_threads).
        saved = {k: v for k, v in (state.get("preset") or {}).items() if k != "threads"}
        wanted = {k: v for k, v in json.loads(json.dumps(asdict(preset))).items() if k != "threads"}
        if saved != wanted or state.get("seed") != seed:
            raise ModelError(
                f"{ckpt / TRAINER_STATE_FILE}: checkpoint was made with another preset or seed; "
                f"remove {ckpt} to start over"
            )
        model = TinyVLA.from_pretrained(ckpt).train()
        opt = _make_optimizer(model, preset.lr, preset.weight_decay)
        _load_optimizer(opt, ckpt / OPTIMIZER_FILE)
        gen.set_state(_load_rng(ckpt / OPTIMIZER_FILE))
        return model, opt, int(state["step"]), gen, list(state.get("losses", []))
    model = _new_model(data, preset, seed, base_lm).train()
    return model, _make_optimizer(model, preset.lr, preset.weight_decay), 0, gen, []


def _fit(
    model: TinyVLA,
    opt: torch.optim.Optimizer,
    data: DemoFrames,
    preset: Preset,
    seed: int,
    step: int,
    gen: torch.Generator,
    losses: list[float],
    out: Path,
    base_lm: Path,
    quiet: bool,
    threads: int,
) -> list[float]:
    batches = PolicyBatches(data, model, preset.switch_weight)
    text = None
    if preset.lm_every:
        text = TextBlocks(build_corpus(seed, preset.corpus_sentences), model.tokenizer, preset.pretrain_block)
    schedule = _lr_lambda(preset, preset.steps)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, schedule)
    if step:  # resumed: put the schedule where it was
        sched.last_epoch = step
        for group, base in zip(opt.param_groups, sched.base_lrs):
            group["lr"] = base * schedule(step)
    model.train()
    with _progress(preset.steps, step, "train policy", quiet) as bar:
        bar.set_postfix(threads=threads)
        while step < preset.steps:
            loss = action_loss(model, batches.sample(preset.batch_size, gen), preset.bin_sigma, preset.scene_weight)
            if text is not None and step % preset.lm_every == 0:
                loss = loss + 0.5 * lm_loss(model.language_model, text.sample(preset.lm_batch, gen))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), preset.grad_clip)
            opt.step()
            sched.step()
            step += 1
            losses.append(round(loss.item(), 5))
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.3f}", threads=threads)
            bar.update()
            if step % preset.checkpoint_every == 0 and step < preset.steps:
                _save_checkpoint(out / CHECKPOINT_DIR, model, opt, gen, step, preset, seed, losses, threads)
    model.eval()
    return losses


# ---- checkpoints: model dir + AdamW state and RNG state as safetensors --------------------------
def _save_checkpoint(
    ckpt: Path,
    model: TinyVLA,
    opt: torch.optim.Optimizer,
    gen: torch.Generator,
    step: int,
    preset: Preset,
    seed: int,
    losses: list[float],
    threads: int,
) -> None:
    from safetensors.torch import save_file

    model.save_pretrained(ckpt, {"stage": "checkpoint", "step": step, "threads": threads})
    tensors = {"rng_state": gen.get_state()}
    for index, param in enumerate(p for group in opt.param_groups for p in group["params"]):
        state = opt.state.get(param, {})
        for key in ("exp_avg", "exp_avg_sq", "step"):
            if key in state:
                value = torch.as_tensor(state[key]).detach().clone()
                tensors[f"{index}.{key}"] = value.reshape(1) if key == "step" else value
    with atomic_path(ckpt / OPTIMIZER_FILE) as tmp:
        save_file(tensors, str(tmp))
    write_json_atomic(
        ckpt / TRAINER_STATE_FILE,
        {"step": step, "seed": seed, "preset": asdict(preset), "threads": threads, "losses": losses},
    )


def _load_optimizer(opt: torch.optim.Optimizer, path: Path) -> None:
    from safetensors.torch import load_file

    if not path.is_file():
        raise ModelError(f"{path} is missing: the checkpoint cannot resume without its optimizer state")
    tensors = load_file(str(path))
    for index, param in enumerate(p for group in opt.param_groups for p in group["params"]):
        if f"{index}.exp_avg" not in tensors:
            continue
        avg, sq = tensors[f"{index}.exp_avg"], tensors[f"{index}.exp_avg_sq"]
        if avg.shape != param.shape:
            raise ModelError(
                f"{path}: optimizer state {index} has shape {tuple(avg.shape)}, parameter has {tuple(param.shape)}"
            )
        opt.state[param] = {
            "step": tensors[f"{index}.step"].reshape(()).clone(),
            "exp_avg": avg.clone(),
            "exp_avg_sq": sq.clone(),
        }


def _load_rng(path: Path) -> torch.Tensor:
    from safetensors.torch import load_file

    return load_file(str(path))["rng_state"]


def _policy_provenance(
    preset: Preset,
    seed: int,
    data: DemoFrames,
    base_lm: Path,
    losses: list[float],
    seconds: float,
    demos_dir: Path,
    threads: int,
) -> dict[str, Any]:
    base_marker = read_marker(base_lm)
    return {
        "command": _command_line(),
        "stage": "train_policy",
        "preset": asdict(preset),
        "threads": threads,
        "seed": seed,
        "demos_dir": str(demos_dir),
        "data_files": data.files,
        "frames": len(data),
        "instructions": data.instructions,
        "base_lm": {
            "path": str(base_lm),
            "sha256": file_sha256(base_lm / "model.safetensors"),
            "provenance": base_marker.get("provenance", {}),
        },
        "final_loss": float(np.mean(losses[-50:])) if losses else None,
        "seconds": round(seconds, 1),
    }
