"""Training of the embedded tiny pi0.5 (:mod:`interp.models.tiny_pi05`), in two stages as the tiny VLA:

(a) a Gemma base LM pretrained on the instruction corpus (the analogue of PaliGemma's Gemma before
    it became pi0.5; the stage-1 SAE reads its text residuals), with a word-level tokenizer that
    also knows pi0.5's prompt words and the 256 state-bin numbers;
(b) the policy: the knowledge expert starts from the base LM; every step trains the action expert
    by flow matching on action chunks (reading the prefix cache without gradient: knowledge
    insulation) and the knowledge expert on the first action's 7 bin tokens and the scene state,
    both from one prefix pass.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from interp.hf_compat import map_cache_tensors
from interp.models.corpus import build_corpus
from interp.models.data_parallel import Team, run_team
from interp.models.io import read_marker
from interp.models.tiny_pi05 import (
    PrefixPass,
    TinyPI05Config,
    TinyPI05Policy,
    right_padded,
    save_pi05,
    scene_to_state,
)
from interp.models.tiny_vla import save_base_lm
from interp.models.tokenizer import ActionBins, train_tokenizer
from interp.models.train import (
    KeptFrames,
    Preset,
    TextBlocks,
    _lr_lambda,
    _make_optimizer,
    _progress,
    demo_files,
    lm_loss,
    noop_mask,
    seeded,
)
from rollouts.datasets import open_demos
from vla_steer.errors import UnknownNameError, VlaSteerError
from vla_steer.files import file_sha256
from vla_steer.threads import cpu_settings

#: Words of pi0.5's prompt and the state-bin numbers, so the word-level tokenizer has them all.
N_STATE_BINS = 256
NUMBER_EMBEDDINGS = ("random", "ordered")
LAST_STEP_DIR = "last_step"  # with weight averaging, the raw weights of the same run go here
PROMPT_WORDS = "task : , state ; action " + " ".join(str(b) for b in range(N_STATE_BINS))


@dataclass(frozen=True)
class PI05Preset:
    """The model's sizes; ``schedule`` is the tiny VLA's :class:`~interp.models.train.Preset` for every
    corpus, step, batch, learning-rate and loss-weight knob both stages share with it."""

    name: str = "default"
    width: int = 128
    depth: int = 4
    ffn: int = 512
    expert_width: int = 64
    expert_ffn: int = 256
    chunk: int = 8
    # acting (saved in the model's config): Euler steps, actions executed per chunk, noise scale
    # (chosen by closed-loop evaluation: benchmarks/RESULTS.md)
    denoise_steps: int = 10
    n_action_steps: int = 4
    noise_scale: float = 0.5
    token_weight: float = 1.0  # knowledge expert: the first action's bin tokens
    # flow matching draws (noise, t) this many times per prefix: the prefix pass (vision tower and
    # knowledge expert) is most of a step, the small action expert's extra rows are cheap
    flow_samples: int = 1
    # the saved weights are an exponential moving average of the trained ones (0 = the last step's)
    ema_decay: float = 0.0
    # knowledge insulation (pi0.5): no gradient from the action expert into the knowledge expert;
    # False is a diagnostic (is insulation what limits it?), not pi0.5's training
    insulate: bool = True
    # the perception path (TinyPI05Config.scene_in_state / perception): a scene estimate read from the
    # cameras and the robot state goes into the prompt's state bins, as the tiny VLA feeds its estimate
    # into its state token; trained by its own scene regression (weight scene_weight)
    scene_in_state: bool = False
    perception: str = "image_tokens"
    # the bin numbers' input embeddings: "random" (the base LM's init: it never sees a number in its
    # corpus, so nothing orders them) or "ordered" (ordered_number_rows: Fourier features of the number,
    # the structure a pretrained LM's number tokens have, which PaliGemma's Gemma brings to pi0.5)
    number_embeddings: str = "random"
    # scene_weight: the scene regression, the knowledge expert's only supervision of where things are
    # (the action expert's gradient does not reach it: knowledge insulation)
    schedule: Preset = field(default_factory=lambda: Preset("pi05", scene_weight=4.0))
    # training processes, one core each (interp.models.data_parallel): the schedule's batches are
    # split between them (a seed's run is the same for any count, up to float rounding); two processes
    # train faster on 2 cores than one process on both threads (benchmarks/pi05_train_step.py)
    workers: int = 2

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise VlaSteerError(f"preset {self.name}: workers {self.workers}; expected 1 or more")
        if self.number_embeddings not in NUMBER_EMBEDDINGS:
            raise VlaSteerError(
                f"preset {self.name}: number_embeddings {self.number_embeddings!r}; "
                f"expected one of {list(NUMBER_EMBEDDINGS)}"
            )

    def config(self, vocab_size: int, image_size: int, scene_dim: int) -> TinyPI05Config:
        return TinyPI05Config(
            vocab_size=vocab_size,
            width=self.width,
            depth=self.depth,
            ffn=self.ffn,
            expert_width=self.expert_width,
            expert_ffn=self.expert_ffn,
            image_size=image_size,
            scene_dim=scene_dim,
            scene_in_state=self.scene_in_state and scene_dim > 0,
            perception=self.perception,
            chunk=self.chunk,
            denoise_steps=self.denoise_steps,
            n_action_steps=self.n_action_steps,
            noise_scale=self.noise_scale,
        )


PI05_PRESETS = {
    "default": PI05Preset(),
    # the default for 4500 policy steps; the shipped tiny-pi05-default is this preset, seed 0, on two
    # processes (interp/models/checkpoints/TRAINED_BY.md)
    "long": PI05Preset("long", schedule=Preset("pi05-long", steps=4500, scene_weight=4.0)),
    # 2200 steps with 4 flow draws per prefix and weight averaging: fewer steps, more flow rows per step
    "short": PI05Preset(
        "short", flow_samples=4, ema_decay=0.998, schedule=Preset("pi05-short", steps=2200, scene_weight=4.0)
    ),
    # the default with its weights averaged (the average does not feed back into training, so the
    # run's OUT/last_step is the default's own weights for the seed): averaged vs raw, paired per run
    "ema": PI05Preset("ema", ema_decay=0.998),
    "uninsulated": PI05Preset("uninsulated", insulate=False),
    # the perception path on the vision tower's tokens; on keypoints of its own
    "perceive": PI05Preset("perceive", scene_in_state=True),
    "perceive-keypoints": PI05Preset("perceive-keypoints", scene_in_state=True, perception="keypoints"),
    # and with bin numbers whose embeddings are ordered by value (benchmarks/state_readout.py measures
    # how much of what the bins carry random rows lose)
    "perceive-keypoints-ordered": PI05Preset(
        "perceive-keypoints-ordered", scene_in_state=True, perception="keypoints", number_embeddings="ordered"
    ),
    "micro": PI05Preset(
        "micro",
        width=64,
        depth=2,
        ffn=128,
        expert_width=32,
        expert_ffn=64,
        chunk=4,
        denoise_steps=2,
        n_action_steps=2,
        workers=1,
        schedule=Preset("pi05-micro", corpus_sentences=2_000, pretrain_steps=20, steps=20, batch_size=8),
    ),
}


# ---- (a) the Gemma base LM ------------------------------------------------------------------------
def pi05_tokenizer(sentences: Sequence[str]) -> Any:
    return train_tokenizer([*sentences, PROMPT_WORDS])


def ordered_number_rows(count: int, width: int, generator: torch.Generator, periods: int = 16) -> torch.Tensor:
    """``[count, width]`` embeddings of the numbers 0..count-1 ordered by value: sine and cosine of the
    number at ``periods`` periods from 4 to 4 * count (geometric; the longest are monotone over the range,
    the shortest tell neighbours apart), mapped into the width by a random orthonormal map. Pretrained
    LMs' number tokens carry such Fourier features (Zhou et al., arXiv 2406.03445); the tiny base
    LM's corpus has no numbers to learn them from."""
    if 2 * periods > width:
        raise VlaSteerError(f"ordered_number_rows: {2 * periods} Fourier features do not fit width {width}")
    lengths = torch.logspace(math.log10(4.0), math.log10(4.0 * count), periods, dtype=torch.float64)
    angles = 2 * math.pi * torch.arange(count, dtype=torch.float64)[:, None] / lengths[None]
    features = torch.cat([angles.sin(), angles.cos()], dim=1) / math.sqrt(periods)  # unit rows
    basis, _ = torch.linalg.qr(torch.randn(width, 2 * periods, generator=generator, dtype=torch.float64))
    return (features @ basis.T).float()


def number_token_ids(tokenizer: Any) -> torch.Tensor:
    """The token ids of the state-bin numbers 0..255, in order (words of :data:`PROMPT_WORDS`)."""
    ids = torch.tensor([tokenizer.convert_tokens_to_ids(str(b)) for b in range(N_STATE_BINS)])
    if (ids == tokenizer.unk_token_id).any():
        raise VlaSteerError(f"the tokenizer has no word for some bin numbers 0..{N_STATE_BINS - 1}")
    return ids


def order_number_embeddings(model: nn.Module, tokenizer: Any, seed: int) -> None:
    """Overwrite the bin numbers' rows of ``model``'s input embeddings with :func:`ordered_number_rows`,
    scaled to the mean norm of the other rows (the tied output side sees the same rows)."""
    table = model.get_input_embeddings().weight
    ids = number_token_ids(tokenizer)
    rows = ordered_number_rows(N_STATE_BINS, table.shape[1], torch.Generator().manual_seed(seed))
    others = torch.ones(table.shape[0], dtype=torch.bool)
    others[ids] = False
    with torch.no_grad():
        table[ids] = rows * table[others].norm(dim=1).mean()


def pretrain_gemma(
    sentences: Sequence[str],
    tokenizer: Any,
    preset: PI05Preset,
    seed: int,
    quiet: bool = False,
    team: Team = Team.solo(),
) -> tuple[nn.Module, float]:
    """A ``GemmaForCausalLM`` of the knowledge expert's size trained on ``sentences``; (model, final loss)."""
    from transformers import GemmaForCausalLM

    config, plan = preset.config(len(tokenizer), 64, 0), preset.schedule
    with seeded(seed):
        model = GemmaForCausalLM(config.gemma())
    if preset.number_embeddings == "ordered":
        order_number_embeddings(model, tokenizer, seed)
    team.start_in_sync(model)
    blocks = TextBlocks(sentences, tokenizer, plan.pretrain_block)
    gen = team.generator(seed)
    opt = _make_optimizer(model, plan.pretrain_lr, plan.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _schedule(plan, plan.pretrain_steps))
    losses: list[float] = []
    model.train()
    with _progress(plan.pretrain_steps, 0, "pretrain Gemma base LM", quiet or not team.leads) as bar:
        for _ in range(plan.pretrain_steps):
            loss = lm_loss(model, team.mine(blocks.sample(plan.pretrain_batch, gen)))
            _step(model, opt, sched, loss, plan.grad_clip, team)
            losses.append(team.mean(loss.detach()).item())
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
            bar.update()
    return model.eval(), float(np.mean(losses[-20:]))


def _schedule(plan: Preset, total: int):
    """The tiny VLA's warmup + cosine, the warmup capped at a tenth of the stage."""
    return _lr_lambda(replace(plan, warmup=max(1, min(plan.warmup, total // 10))), total)


def _step(
    model: nn.Module, opt: torch.optim.Optimizer, sched: Any, loss: torch.Tensor, clip: float, team: Team = Team.solo()
) -> None:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    team.average_gradients(model.parameters())
    nn.utils.clip_grad_norm_(model.parameters(), clip)
    opt.step()
    sched.step()


# ---- (b) action chunks from the demos ---------------------------------------------------------------
@dataclass
class ChunkFrames:
    """Every kept frame of every demo, with the chunk of actions that follows it in its episode."""

    images: dict[str, torch.Tensor]  # camera -> (N, H, W, 3) uint8
    states: np.ndarray  # (N, 9) robot_states
    chunks: np.ndarray  # (N, chunk, 7) the frame's action and the next chunk-1
    chunk_valid: np.ndarray  # (N, chunk) False past the episode's end or on a recovery push
    instruction_index: np.ndarray
    instructions: list[str]
    files: list[dict[str, Any]]
    scene_state: np.ndarray | None
    scene_names: list[str] = field(default_factory=list)

    @property
    def image_size(self) -> int:
        return int(next(iter(self.images.values())).shape[1])


def episode_chunks(actions: np.ndarray, valid: np.ndarray, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """(T, chunk, 7) windows ``actions[t:t+chunk]`` (the last action repeated past the end) and their
    validity (False past the end or where ``valid`` is False)."""
    steps = len(actions)
    index = np.arange(steps)[:, None] + np.arange(chunk)[None]
    inside = index < steps
    clipped = np.minimum(index, steps - 1)
    return actions[clipped], inside & valid[clipped]


def load_chunk_frames(demos_dir: str | Path, cameras: Sequence[str], chunk: int) -> ChunkFrames:
    """The frames the tiny VLA trains on (no no-ops, no recovery pushes), each with its action chunk."""
    kept, chunks, valid, files = KeptFrames(cameras), [], [], []
    for path in demo_files(Path(demos_dir)):
        frames = 0
        with open_demos(path) as demo_file:
            for demo in demo_file:
                acts = demo.actions
                keep = noop_mask(acts) & ~demo.perturbed
                windows, ok = episode_chunks(acts, ~demo.perturbed, chunk)
                kept.add(demo, keep)
                chunks.append(windows[keep])
                valid.append(ok[keep])
                frames += int(keep.sum())
            files.append({"file": path.name, "sha256": file_sha256(path), "demos": len(demo_file), "frames": frames})
    return ChunkFrames(
        kept.stacked_images(),
        np.concatenate(kept.states),
        np.concatenate(chunks),
        np.concatenate(valid),
        np.concatenate(kept.index),
        kept.instructions,
        files,
        kept.scene_state(),
        list(kept.scene_names or []),
    )


def scene_statistics(scene_state: np.ndarray) -> dict[str, list[float]]:
    """The standardisation of the scene targets (saved in norm_stats.json as ``scene_mean`` / ``scene_std``)."""
    std = scene_state.std(0)
    return {"scene_mean": scene_state.mean(0).tolist(), "scene_std": np.where(std > 1e-6, std, 1.0).tolist()}


def scene_units(policy: TinyPI05Policy, data: ChunkFrames) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) of the scene's standardised units: the training demos' when the policy's norm
    records them (``scene_mean`` / ``scene_std``), else those of ``data`` (exact only on the demos the
    policy was trained on)."""
    stats = policy.norm if "scene_std" in policy.norm else scene_statistics(data.scene_state)
    return np.asarray(stats["scene_mean"]), np.asarray(stats["scene_std"])


def policy_norm(data: ChunkFrames) -> dict[str, Any]:
    """The normalisation a policy trained on ``data`` saves: the state's q01 / q99 and the scene's units."""
    return {
        "state_q01": np.quantile(data.states, 0.01, axis=0).tolist(),
        "state_q99": np.quantile(data.states, 0.99, axis=0).tolist(),
        **(scene_statistics(data.scene_state) if data.scene_state is not None else {}),
    }


class ChunkBatches:
    """Random training batches: observations in the policy's form, prompts, chunks, targets."""

    def __init__(self, data: ChunkFrames, policy: TinyPI05Policy):
        self.data, self.policy = data, policy
        self.norm_states = policy.normalize_state(data.states)
        bins = ActionBins(policy.config.vocab_size)
        self.first_ids = torch.as_tensor(bins.encode(data.chunks[:, 0]), dtype=torch.long)
        self.scene = None
        if data.scene_state is not None and policy.config.scene_dim:
            mean, std = scene_units(policy, data)
            self.scene = torch.as_tensor((data.scene_state - mean) / std, dtype=torch.float32)

    def sample(self, batch: int, generator: torch.Generator, team: Team = Team.solo()) -> dict[str, Any]:
        """This worker's rows of a ``batch``-row draw (all of it for one process)."""
        idx = team.mine(torch.randint(0, len(self.data.states), (batch,), generator=generator))
        pixels = torch.stack([self.data.images[cam][idx] for cam in self.policy.config.cameras], dim=1)
        pixels = pixels.permute(0, 1, 4, 2, 3).float() / 127.5 - 1.0
        out = {
            "pixels": pixels,
            "states": torch.as_tensor(self.norm_states[idx.numpy()], dtype=torch.float32),
            "instructions": [self.data.instructions[self.data.instruction_index[i]] for i in idx.tolist()],
            "first_ids": self.first_ids[idx],
            "chunks": torch.as_tensor(self.data.chunks[idx.numpy()], dtype=torch.float32),
            "chunk_valid": torch.as_tensor(self.data.chunk_valid[idx.numpy()]),
        }
        if self.scene is not None:
            out["scene"] = self.scene[idx]
        return out


# ---- (b) the losses ---------------------------------------------------------------------------------
def batch_prompts(policy: TinyPI05Policy, batch: dict[str, Any]) -> tuple[list[str], dict[str, torch.Tensor]]:
    """The batch's whole prompts (given as ``prompts``, or made from ``instructions`` and ``states``) and,
    with the perception path, its scene regression: the estimate goes into the prompt's state bins as
    it does when acting (detached: bins carry no gradient), so training sees the inputs acting sees."""
    if "prompts" in batch:
        return list(batch["prompts"]), {}
    states, losses = batch["states"], {}
    if policy.model.scene_encoder is not None:
        estimate = policy.model.perceive(batch["pixels"], states)
        if "scene" in batch:
            losses["perception"] = F.mse_loss(estimate, batch["scene"])
        states = torch.cat([states, scene_to_state(estimate.detach())], dim=1)
    prompts = [policy.prompt(text, row) for text, row in zip(batch["instructions"], states.double().numpy())]
    return prompts, losses


def knowledge_losses(
    policy: TinyPI05Policy, batch: dict[str, Any], insulate: bool = True
) -> tuple[dict[str, torch.Tensor], PrefixPass]:
    """One prefix pass over [images][prompt + the first action's 7 bin tokens] for the knowledge
    expert's own losses (next-token cross-entropy on those tokens, the scene regression from its
    image positions), and the prefix the action expert reads (:func:`insulated_prefix`; with
    ``insulate=False`` its cache keeps its gradient)."""
    model, tokenizer = policy.model, policy.tokenizer
    prompts, losses = batch_prompts(policy, batch)
    tokens, masks = right_padded(
        [tokenizer(p)["input_ids"] + ids for p, ids in zip(prompts, batch["first_ids"].tolist())]
    )
    length = tokens.shape[1]
    img_masks = torch.ones(batch["pixels"].shape[:2], dtype=torch.bool)
    embeds, pad, _ = model.embed_prefix(batch["pixels"], img_masks, tokens, masks)
    prefix = model.prefix_pass(embeds, pad)
    hidden = prefix.hidden
    n_image = embeds.shape[1] - length
    ends = n_image + masks.sum(1) - 7  # first action token's position per row
    where = ends[:, None] + torch.arange(-1, 6)[None]  # the positions that predict the 7 tokens
    picked = hidden.gather(1, where[..., None].expand(-1, -1, hidden.shape[-1]))
    logits = policy.model.paligemma_with_expert.paligemma.lm_head(picked)
    losses["tokens"] = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), batch["first_ids"].reshape(-1))
    if model.scene_head is not None and "scene" in batch:
        losses["scene"] = F.mse_loss(model.scene_estimate(hidden, n_image), batch["scene"])
    return losses, insulated_prefix(prefix, ends[:, None] + torch.arange(7)[None], insulate)


def insulated_prefix(prefix: PrefixPass, hidden_positions: torch.Tensor, insulate: bool = True) -> PrefixPass:
    """The prefix as the action expert sees it: its cache detached (knowledge insulation: no gradient
    from the action expert into the knowledge expert; kept with ``insulate=False``) and the positions
    ``hidden_positions`` ``[B, k]`` (the action-bin tokens, which the action expert must not read) masked out. Prompt
    positions precede them and attention is causal, so their keys and values are those of a pass
    over the images and the prompt alone."""
    mask = prefix.mask.clone()
    mask.scatter_(1, hidden_positions, 0)
    if not insulate:
        return PrefixPass(prefix.cache, mask, prefix.hidden)
    return PrefixPass(map_cache_tensors(prefix.cache, torch.Tensor.detach), mask, prefix.hidden.detach())


def repeated_prefix(prefix: PrefixPass, times: int) -> PrefixPass:
    """Each row of ``prefix`` repeated ``times`` times in place (row i -> rows i*times .. i*times+times-1)."""
    if times == 1:
        return prefix

    def repeat(tensor: torch.Tensor) -> torch.Tensor:
        return tensor.repeat_interleave(times, dim=0)

    return PrefixPass(map_cache_tensors(prefix.cache, repeat), repeat(prefix.mask), repeat(prefix.hidden))


def flow_times(count: int, generator: torch.Generator) -> torch.Tensor:
    """pi0's flow-matching times: Beta(1.5, 1) scaled into [0.001, 1], drawn from ``generator`` (the
    run's seeded stream; torch's Beta sampler takes none, and drawing from the global stream made
    every training run differ). Beta(a, 1) is U ** (1 / a): its CDF is x ** a."""
    return torch.rand(count, generator=generator, dtype=torch.float64).pow(1 / 1.5).float() * 0.999 + 0.001


def flow_matching_loss(
    policy: TinyPI05Policy,
    batch: dict[str, Any],
    generator: torch.Generator,
    prefix: PrefixPass,
    samples: int = 1,
    team: Team = Team.solo(),
) -> torch.Tensor:
    """pi0's flow matching on the chunk: x_t = t noise + (1 - t) actions, target velocity noise - actions,
    the action expert reading ``prefix`` (insulated: :func:`knowledge_losses`); ``samples`` draws of
    (noise, t) per row. In a team, ``batch`` is this worker's rows: the noise and times are drawn for the
    whole batch and sliced, and the mean is over the whole batch's valid steps (the workers' gradients
    are averaged, hence the factor ``team.size``), so the team's step is the one process's."""
    model, prefix = policy.model, repeated_prefix(prefix, samples)
    actions = batch["chunks"].repeat_interleave(samples, dim=0)
    noise = team.mine(torch.randn((len(actions) * team.size, *actions.shape[1:]), generator=generator))
    t = team.mine(flow_times(len(actions) * team.size, generator))
    x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * actions
    error = (model.velocity(prefix, x_t, t) - (noise - actions)) ** 2
    valid = batch["chunk_valid"].repeat_interleave(samples, dim=0)[..., None].float()
    return (error * valid).sum() * team.size / (team.total(valid.sum()) * actions.shape[-1]).clamp(min=1.0)


@dataclass
class PI05TrainResult:
    out: Path
    steps: int
    final_losses: dict[str, float]
    seconds: float
    threads: int
    workers: int = 1


def train_pi05(
    demos_dir: str | Path,
    out: str | Path,
    preset: str = "default",
    seed: int = 0,
    quiet: bool = False,
    steps: int | None = None,
    workers: int | None = None,
) -> PI05TrainResult:
    """Both stages from scratch; saves the base LM to ``out/base_lm`` and the policy to ``out`` (with
    weight averaging, the average, and the last step's weights to ``out/last_step``). ``workers``
    (default: the preset's) data-parallel processes share each batch, one core each."""
    if preset not in PI05_PRESETS:
        raise UnknownNameError("preset", preset, sorted(PI05_PRESETS))
    settings, out = PI05_PRESETS[preset], Path(out)
    settings = replace(settings, schedule=replace(settings.schedule, steps=steps)) if steps else settings
    settings = replace(settings, workers=settings.workers if workers is None else workers)
    if settings.workers == 1:
        return _train(Team.solo(), demos_dir, out, settings, seed, quiet)
    team = Team(0, settings.workers)  # refuse an uneven split before any process starts
    team.share(settings.schedule.batch_size, "batch size")
    team.share(settings.schedule.pretrain_batch, "pretrain batch")
    started = time.time()
    run_team(_train, settings.workers, demos_dir, out, settings, seed, quiet)
    provenance = read_marker(out)["provenance"]
    return PI05TrainResult(
        out,
        settings.schedule.steps,
        provenance["final_losses"],
        time.time() - started,
        provenance["threads"],
        settings.workers,
    )


def _train(
    team: Team, demos_dir: str | Path, out: Path, settings: PI05Preset, seed: int, quiet: bool
) -> PI05TrainResult | None:
    """One worker's whole run (the lead's writes the files and returns the result)."""
    plan = settings.schedule
    started = time.time()
    with cpu_settings(plan.threads if team.size == 1 else 1) as threads:
        data = load_chunk_frames(demos_dir, ("agentview", "eye_in_hand"), settings.chunk)
        sentences = build_corpus(seed, plan.corpus_sentences)
        tokenizer = pi05_tokenizer(sentences)
        base, base_loss = pretrain_gemma(sentences, tokenizer, settings, seed, quiet, team)
        if team.leads:
            save_base_lm(
                base,
                tokenizer,
                out / "base_lm",
                {"stage": "pretrain_gemma", "preset": asdict(settings), "seed": seed, "final_loss": base_loss},
            )
        config = settings.config(len(tokenizer), data.image_size, len(data.scene_names) if plan.scene_weight else 0)
        with seeded(seed + 1):
            policy = TinyPI05Policy(config, tokenizer, policy_norm(data))
        policy.model.language_model.load_state_dict(base.model.state_dict())
        team.start_in_sync(policy)
        losses, average = _fit(policy, ChunkBatches(data, policy), settings, seed, quiet, team)
        team.check_in_sync(policy)
    if not team.leads:
        return None
    seconds = time.time() - started
    provenance = {
        "stage": "train_pi05",
        "preset": asdict(settings),
        "seed": seed,
        "threads": threads,
        "workers": team.size,
        "data_files": data.files,
        "frames": int(len(data.states)),
        "seconds": round(seconds, 1),
        "final_losses": {k: float(np.mean(v[-50:])) for k, v in losses.items() if v},
    }
    policy.eval()
    if average.average:
        # the last step's weights too, so one run compares averaged and raw weights on paired seeds
        save_pi05(policy, out / LAST_STEP_DIR, {**provenance, "weights": "last step (not averaged)"})
        average.copy_to_model()
    save_pi05(
        policy,
        out,
        {**provenance, "weights": f"average (decay {settings.ema_decay})" if average.average else "last step"},
    )
    return PI05TrainResult(out, plan.steps, provenance["final_losses"], seconds, threads, team.size)


def _fit(
    policy: TinyPI05Policy, batches: ChunkBatches, preset: PI05Preset, seed: int, quiet: bool, team: Team = Team.solo()
) -> tuple[dict[str, list[float]], "WeightAverage"]:
    """The policy trained in place (its last step's weights) and the losses (the workers' mean), with
    the weights' average (kept by the lead only: the workers' weights are equal)."""
    plan, gen = preset.schedule, team.generator(seed)
    opt = _make_optimizer(policy, plan.lr, plan.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _schedule(plan, plan.steps))
    losses: dict[str, list[float]] = {"flow": [], "tokens": [], "scene": [], "perception": []}
    policy.train()
    average = WeightAverage(policy, preset.ema_decay if team.leads else 0.0)
    with _progress(plan.steps, 0, "train tiny pi0.5", quiet or not team.leads) as bar:
        for _ in range(plan.steps):
            parts = fit_step(policy, batches, preset, plan.batch_size, gen, opt, sched, team)
            average.update()
            for key, value in zip(parts, team.mean(torch.stack([v.detach() for v in parts.values()])).tolist()):
                losses[key].append(value)
            bar.set_postfix({k: f"{np.mean(v[-20:]):.3f}" for k, v in losses.items() if v})
            bar.update()
    return losses, average


def fit_step(
    policy: TinyPI05Policy,
    batches: ChunkBatches,
    preset: PI05Preset,
    batch_size: int,
    generator: torch.Generator,
    opt: torch.optim.Optimizer,
    sched: Any,
    team: Team = Team.solo(),
) -> dict[str, torch.Tensor]:
    """One optimiser step on a fresh ``batch_size``-row batch (this worker's rows of it): one prefix pass
    serves both experts' losses (returned, this worker's)."""
    plan = preset.schedule
    weights = {"flow": 1.0, "tokens": preset.token_weight, "scene": plan.scene_weight, "perception": plan.scene_weight}
    batch = batches.sample(batch_size, generator, team)
    knowledge, prefix = knowledge_losses(policy, batch, preset.insulate)
    parts = {"flow": flow_matching_loss(policy, batch, generator, prefix, preset.flow_samples, team), **knowledge}
    _step(policy, opt, sched, sum(weights[k] * v for k, v in parts.items()), plan.grad_clip, team)
    return parts


class WeightAverage:
    """An exponential moving average of a module's parameters (decay 0: none, the last step's weights)."""

    def __init__(self, module: nn.Module, decay: float):
        self.decay, self.params = decay, [p for p in module.parameters() if p.requires_grad]
        self.average = [p.detach().clone() for p in self.params] if decay > 0 else []

    @torch.no_grad()
    def update(self) -> None:
        for value, param in zip(self.average, self.params):
            value.lerp_(param, 1.0 - self.decay)

    @torch.no_grad()
    def copy_to_model(self) -> None:
        for param, value in zip(self.params, self.average):
            param.copy_(value)
