"""Golden outputs: a saved model directory that can tell whether it still computes what it did.

Saving writes, next to the weights, a few inputs and the token ids the model produced for them;
loading recomputes them and raises :class:`ModelError` at the first sample that differs. That
catches what no shape check can: a dependency that changed the numerics, or a call argument that
some transformers release drops without a word (the KV cache once was: cached decoding then saw
one token and no context, and the shipped policy's actions were garbage).

Files (both human-openable)::

    golden.json          which inputs, the ids produced at save time, the smallest logit margin of
                         each sample, and the package versions that wrote them
    golden.safetensors   the tiny VLA's stored observations: one uint8 tensor [N, H, W, 3] per camera
                         key (``agentview_image``, ...) and ``robot_states`` [N, 9] float64

Tiny VLA: each sample is (observation, instruction) -> the 7 action token ids of greedy KV-cached
decoding (what ``act()`` runs), cross-checked against a full teacher-forced forward. Base LM: each
sample is a prompt -> its greedy next token ids, KV-cached, cross-checked the same way. Tiny pi0.5:
each sample is (observation, instruction, noise seed) -> the action chunk its flow denoises from that
seed's noise; actions are continuous, so they must agree within ``PI05_TOLERANCE`` (float noise of
another thread count is ~1e-6; a dropped cache or mask changes them by tenths).

Samples are chosen at save time from a pool of candidates by their logit margin (top-1 minus
runner-up over every decoded step), so float noise (another thread count, another BLAS) cannot
flip a stored id while a real change of the computation does. A save whose KV-cached decode
disagrees with its own full forward refuses to write anything: the environment is broken then.
"""
from __future__ import annotations

import platform
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from interp.hf_compat import call_forward, output_cache, transformers_version
from interp.models.io import MARKER_FILE, read_json, read_marker
from vla_steer.errors import ModelError
from vla_steer.files import atomic_path, file_sha256, toolkit_version, write_json_atomic

GOLDEN_FILE, GOLDEN_TENSORS = "golden.json", "golden.safetensors"
GOLDEN_FORMAT, GOLDEN_VERSION = "vla-steer golden outputs", 1
PI05_TOLERANCE = 1e-4       # largest |action difference| a tiny pi0.5 golden sample may show
N_OBSERVATIONS = 3          # stored observations (3 x 2 cameras x 64x64x3 uint8 = 72 KiB for the default)
N_SAMPLES = 6               # samples kept from the candidate pool
LM_NEW_TOKENS = 6
DEFAULT_PROMPTS = ("open the top drawer", "turn on the", "put the bowl on the", "close the top drawer of the",
                   "turn off the stove", "the gripper moves", "lift the bowl", "the drawer is")
CAUSE = ("The model no longer computes what it computed when it was saved; typical causes: a dependency changed "
         "numerics, or a call argument is being dropped (e.g. by another transformers version)")


def environment() -> dict[str, str]:
    """The versions that decide a model's numerics."""
    import tokenizers

    return {"vla_steer": toolkit_version(), "transformers": transformers_version(), "torch": torch.__version__,
            "tokenizers": tokenizers.__version__, "numpy": np.__version__, "python": platform.python_version()}


def _versions(env: Mapping[str, Any]) -> str:
    return ", ".join(f"{k} {env.get(k, '?')}" for k in ("transformers", "torch", "tokenizers"))


@contextmanager
def _evaluating(module: nn.Module) -> Iterator[None]:
    """Eval mode and no autograd for the duration; the caller's training mode is restored."""
    was_training = module.training
    module.eval()
    try:
        with torch.inference_mode():
            yield
    finally:
        module.train(was_training)


def _margin(logits: torch.Tensor, chosen: Sequence[int], offset: int = 0) -> float:
    """Smallest ``logit[chosen] - max(other logits)`` over steps; logits (steps, V) over ids offset.."""
    logits = logits.double()
    index = torch.as_tensor([c - offset for c in chosen])
    picked = logits.gather(1, index[:, None])[:, 0]
    others = logits.scatter(1, index[:, None], float("-inf")).max(dim=1).values
    return float((picked - others).min())


def _select(margins: Sequence[float], n: int, what: str) -> list[int]:
    """The ``n`` candidates with the largest margins, in candidate order; ModelError when fewer than
    ``n`` agree between the cached decode and the full forward (margin <= 0)."""
    order = sorted(range(len(margins)), key=lambda i: -margins[i])[:n]
    bad = sum(m <= 0 for m in margins)
    if len(order) < n or any(margins[i] <= 0 for i in order):
        raise ModelError(
            f"refusing to write golden outputs: the KV-cached decode and a full forward of the {what} disagree "
            f"on {bad} of {len(margins)} candidate inputs, so this environment ({_versions(environment())}) "
            "does not compute the model correctly (is the KV cache argument reaching the decoder?)")
    return sorted(order)


# ---- the tiny VLA ---------------------------------------------------------------------------
def default_instructions() -> list[str]:
    from rollouts import tasks as T

    return [T.instruction_for(task, style) for task, style in
            (("open_drawer", ""), ("stove_on", "quickly"), ("bowl_on_plate", ""), ("close_drawer", "slowly"))]


def all_task_instructions() -> list[str]:
    """Every tabletop task instruction in every style, as the env phrases it."""
    from rollouts import tasks as T

    return [T.instruction_for(task, style) for task in T.TASKS for style in T.styles_for(task)]


def synthetic_observations(model: Any, n: int = N_OBSERVATIONS, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Seeded observations at the model's image size: blocky random images, plausible states."""
    from interp.models.tiny_vla import CAMERA_OBS_KEYS, STATE_KEY

    cfg, stats = model.config, model.norm_stats
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        obs = {CAMERA_OBS_KEYS[cam]: _blocky_image(rng, cfg.image_size) for cam in cfg.cameras}
        obs[STATE_KEY] = stats.state_mean + 0.5 * stats.state_std * rng.standard_normal(cfg.state_dim)
        out.append(obs)
    return out


def _blocky_image(rng: np.random.Generator, size: int) -> np.ndarray:
    """A seeded random uint8 image ``[size, size, 3]`` of 8 x 8 uniform blocks."""
    block = max(1, size // 8)
    coarse = rng.integers(0, 256, (-(-size // block),) * 2 + (3,), dtype=np.uint8)
    return np.kron(coarse, np.ones((block, block, 1), np.uint8))[:size, :size]


def tabletop_observations(image_size: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """First observations of three tabletop tasks (drawer, stove, bowl), rendered at ``image_size``."""
    from rollouts.env import TabletopEnv

    out = []
    for k, task in enumerate(("open_drawer", "stove_on", "bowl_on_plate")):
        env = TabletopEnv(task, image_size=image_size)
        try:
            obs, _ = env.reset(seed=seed + k)
        finally:
            env.close()
        out.append(obs)
    return out


def _policy_pass(model: Any, obs: Mapping[str, Any], instruction: str) -> tuple[list[int], list[int], torch.Tensor]:
    """(KV-cached action ids, argmax ids of the full teacher-forced forward, its action logits)."""
    images, states = model.prepare_images([obs]), model.prepare_states([obs])
    ids, mask = model.prepare_instructions([instruction])
    embeds, attn = model.prefix(images, ids, mask, states)
    cached = model.decode_action_ids(embeds, attn)
    logits = model.action_logits(images, ids, mask, states, cached)[0, :, model.bins.first_id:]
    full = (logits.argmax(dim=-1) + model.bins.first_id).tolist()
    return cached[0].tolist(), full, logits


def make_policy_golden(model: Any, observations: Sequence[Mapping[str, Any]] | None = None,
                       instructions: Sequence[str] | None = None,
                       n_samples: int = N_SAMPLES) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """golden.json content and golden.safetensors tensors of a tiny VLA: ``n_samples`` of the
    observation x instruction candidates (default: seeded synthetic observations, four task
    instructions), chosen by logit margin."""
    from interp.models.tiny_vla import CAMERA_OBS_KEYS, STATE_KEY

    observations = list(observations) if observations is not None else synthetic_observations(model)
    instructions = list(instructions) if instructions is not None else default_instructions()
    keys = [CAMERA_OBS_KEYS[cam] for cam in model.config.cameras] + [STATE_KEY]
    candidates, margins = [], []
    with _evaluating(model):
        for j, obs in enumerate(observations):
            for text in instructions:
                cached, _, logits = _policy_pass(model, obs, text)
                candidates.append((j, text, cached))
                margins.append(_margin(logits, cached, model.bins.first_id))
    chosen = _select(margins, min(n_samples, len(candidates)), "tiny VLA")
    used = sorted({candidates[i][0] for i in chosen})
    tensors = _observation_tensors(observations, used, keys, STATE_KEY)
    samples = []
    for index, i in enumerate(chosen):
        j, text, ids = candidates[i]
        samples.append({"index": index, "observation": used.index(j), "instruction": text,
                        "instruction_ids": [int(t) for t in model.encode_instruction(text)],
                        "action_ids": [int(t) for t in ids],
                        "action": [round(float(a), 6) for a in model.ids_to_action(np.array([ids]))[0]],
                        "margin": round(margins[i], 6)})
    return _observation_record("tiny_vla", keys, samples), tensors


def _observation_tensors(observations: Sequence[Mapping[str, Any]], used: Sequence[int], keys: Sequence[str],
                         state_key: str) -> dict[str, torch.Tensor]:
    """golden.safetensors of observations ``used``: uint8 camera images, the float64 state."""
    stacked = {key: torch.as_tensor(np.stack([np.asarray(observations[j][key]) for j in used])) for key in keys}
    return {k: v.to(torch.float64) if k == state_key else v.to(torch.uint8) for k, v in stacked.items()}


def _observation_record(kind: str, keys: Sequence[str], samples: list[dict], **extra: Any) -> dict[str, Any]:
    return {"format": GOLDEN_FORMAT, "format_version": GOLDEN_VERSION, "kind": kind, "written_with": environment(),
            "tensors": GOLDEN_TENSORS, **extra, "observation_keys": list(keys), "samples": samples}


def _stored_observations(directory: Path, kind: str) -> tuple[dict[str, Any], list[dict[str, np.ndarray]]]:
    """The golden record of a policy directory and the observations its tensors hold."""
    record = _read_record(directory, kind)
    tensors = _read_tensors(directory, record)
    return record, [{k: t[i].numpy() for k, t in tensors.items()} for i in range(_n_observations(tensors))]


def verify_policy(model: Any, directory: str | Path) -> dict[str, Any]:
    """Recompute a tiny VLA's golden samples; ModelError naming the first that differs. Returns the record."""
    directory = Path(directory)
    record, observations = _stored_observations(directory, "tiny_vla")
    samples = record["samples"]
    failures = []
    with _evaluating(model):
        for sample in samples:
            text, expected = sample["instruction"], [int(t) for t in sample["action_ids"]]
            encoded = [int(t) for t in model.encode_instruction(text)]
            if encoded != [int(t) for t in sample["instruction_ids"]]:
                failures.append((sample, f"the tokenizer now encodes its instruction as {encoded}, not the "
                                         f"{sample['instruction_ids']} stored at save time", None))
                continue
            cached, full, _ = _policy_pass(model, _observation(observations, sample, directory), text)
            _compare_passes(failures, sample, expected, "action ids",
                            (("KV-cached decoding", cached), ("a full forward", full)))
    _raise_first(directory, record, failures, "instruction")
    return record


def _compare_passes(failures: list, sample: Mapping, expected: list[int], what: str,
                    passes: Sequence[tuple[str, list[int]]]) -> None:
    """Record the first decoding path whose ids differ from the stored ones (one failure per sample)."""
    for path, got in passes:
        if got != expected:
            failures.append((sample, f"{path} gives {what} {got}, not the {expected} stored at save time", got))
            return


def _n_observations(tensors: Mapping[str, torch.Tensor]) -> int:
    sizes = {int(t.shape[0]) for t in tensors.values()}
    return sizes.pop() if len(sizes) == 1 else 0


def _observation(observations: list[dict], sample: Mapping[str, Any], directory: Path) -> dict:
    j = sample.get("observation")
    if not isinstance(j, int) or not 0 <= j < len(observations):
        raise ModelError(f"{directory / GOLDEN_FILE}: sample {sample.get('index')} names observation {j!r}; "
                         f"{directory / GOLDEN_TENSORS} holds {len(observations)}")
    return observations[j]


# ---- the base LM ----------------------------------------------------------------------------
def _lm_pass(model: nn.Module, prompt_ids: list[int], n_new: int) -> tuple[list[int], list[int], torch.Tensor]:
    """(KV-cached greedy ids, argmax ids of one full forward over prompt + them, its logits)."""
    out = call_forward(model, input_ids=torch.tensor([prompt_ids]), use_cache=True)
    tokens: list[int] = []
    for step in range(n_new):
        tokens.append(int(out.logits[0, -1].argmax()))
        if step + 1 < n_new:
            out = call_forward(model, input_ids=torch.tensor([tokens[-1:]]), cache=output_cache(out), use_cache=True)
    full_ids = torch.tensor([prompt_ids + tokens[:-1]])
    logits = call_forward(model, input_ids=full_ids, use_cache=False).logits[0, len(prompt_ids) - 1:]
    return tokens, logits.argmax(dim=-1).tolist(), logits


def _prompt_ids(tokenizer: Any, prompt: str) -> list[int]:
    return [int(t) for t in tokenizer(prompt)["input_ids"]]


def make_lm_golden(model: nn.Module, tokenizer: Any, prompts: Sequence[str] | None = None,
                   n_samples: int = N_SAMPLES - 2, n_new: int = LM_NEW_TOKENS) -> dict[str, Any]:
    """golden.json content of a base LM: ``n_samples`` prompts and their greedy next-token ids."""
    prompts = list(prompts) if prompts is not None else list(DEFAULT_PROMPTS)
    candidates, margins = [], []
    with _evaluating(model):
        for prompt in prompts:
            ids = _prompt_ids(tokenizer, prompt)
            tokens, _, logits = _lm_pass(model, ids, n_new)
            candidates.append((prompt, ids, tokens))
            margins.append(_margin(logits, tokens))
    chosen = _select(margins, min(n_samples, len(candidates)), "base LM")
    samples = [{"index": index, "prompt": candidates[i][0], "prompt_ids": candidates[i][1],
                "next_ids": candidates[i][2], "next_text": tokenizer.decode(candidates[i][2]),
                "margin": round(margins[i], 6)} for index, i in enumerate(chosen)]
    return {"format": GOLDEN_FORMAT, "format_version": GOLDEN_VERSION, "kind": "base_lm",
            "written_with": environment(), "new_tokens": n_new, "samples": samples}


def verify_lm(model: nn.Module, tokenizer: Any, directory: str | Path) -> dict[str, Any]:
    """Recompute a base LM's golden samples; ModelError naming the first that differs. Returns the record."""
    directory = Path(directory)
    record = _read_record(directory, "base_lm")
    failures = []
    with _evaluating(model):
        for sample in record["samples"]:
            expected, stored_ids = [int(t) for t in sample["next_ids"]], [int(t) for t in sample["prompt_ids"]]
            encoded = _prompt_ids(tokenizer, sample["prompt"])
            if encoded != stored_ids:
                failures.append((sample, f"the tokenizer now encodes its prompt as {encoded}, not the {stored_ids} "
                                         "stored at save time", None))
                continue
            cached, full, _ = _lm_pass(model, stored_ids, len(expected))
            _compare_passes(failures, sample, expected, "next ids",
                            (("KV-cached greedy decoding", cached), ("a full forward", full)))
    _raise_first(directory, record, failures, "prompt")
    return record


# ---- the tiny pi0.5 ---------------------------------------------------------------------------
def _pi05_chunk(policy: Any, obs: Mapping[str, Any], instruction: str, seed: int) -> tuple[list[int], torch.Tensor]:
    """(the prompt's ids, the chunk ``[chunk, 7]`` denoised from the noise of ``seed``)."""
    prompt = policy.prompt(instruction, policy.observation(obs)["state"])
    ids = [int(t) for t in policy.tokenizer(prompt)["input_ids"]]
    chunk = policy.actions([obs], [prompt], torch.Generator().manual_seed(seed))[0]
    return ids, chunk


def pi05_observations(policy: Any, n: int = N_OBSERVATIONS, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Seeded observations at a tiny pi0.5's image size: blocky random images, states inside q01..q99."""
    from interp.models.tiny_pi05 import CAMERA_OBS_KEYS, STATE_KEY

    cfg, rng = policy.config, np.random.default_rng(seed)
    low, high = np.asarray(policy.norm["state_q01"]), np.asarray(policy.norm["state_q99"])
    out = []
    for _ in range(n):
        obs = {CAMERA_OBS_KEYS[cam]: _blocky_image(rng, cfg.image_size) for cam in cfg.cameras}
        obs[STATE_KEY] = low + (high - low) * rng.uniform(0.2, 0.8, len(low))
        out.append(obs)
    return out


def make_pi05_golden(policy: Any, observations: Sequence[Mapping[str, Any]] | None = None,
                     instructions: Sequence[str] | None = None,
                     n_samples: int = N_SAMPLES) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """golden.json content and golden.safetensors tensors of a tiny pi0.5: ``n_samples`` pairs of the
    observations (default :func:`pi05_observations`) and instructions, each with its own noise seed."""
    from interp.models.tiny_pi05 import CAMERA_OBS_KEYS, STATE_KEY

    observations = list(observations) if observations is not None else pi05_observations(policy)
    instructions = list(instructions) if instructions is not None else default_instructions()
    keys = [CAMERA_OBS_KEYS[cam] for cam in policy.config.cameras] + [STATE_KEY]
    pairs = [(j, text) for j in range(len(observations)) for text in instructions]
    pairs = [pairs[round(k * (len(pairs) - 1) / max(1, n_samples - 1))] for k in range(min(n_samples, len(pairs)))]
    used = sorted({j for j, _ in pairs})
    tensors = _observation_tensors(observations, used, keys, STATE_KEY)
    samples = []
    with _evaluating(policy):
        for index, (j, text) in enumerate(pairs):
            ids, chunk = _pi05_chunk(policy, observations[j], text, seed=index)
            samples.append({"index": index, "observation": used.index(j), "instruction": text, "prompt_ids": ids,
                            "noise_seed": index, "chunk": [[float(a) for a in row] for row in chunk.tolist()]})
    return _observation_record("tiny_pi05", keys, samples, tolerance=PI05_TOLERANCE), tensors


def verify_pi05(policy: Any, directory: str | Path) -> dict[str, Any]:
    """Recompute a tiny pi0.5's golden chunks; ModelError naming the first that differs. Returns the record."""
    directory = Path(directory)
    record, observations = _stored_observations(directory, "tiny_pi05")
    failures = []
    with _evaluating(policy):
        for sample in record["samples"]:
            obs = _observation(observations, sample, directory)
            ids, chunk = _pi05_chunk(policy, obs, sample["instruction"], int(sample["noise_seed"]))
            if ids != [int(t) for t in sample["prompt_ids"]]:
                failures.append((sample, f"the tokenizer now encodes its prompt as {ids[:12]}..., not the "
                                         f"{sample['prompt_ids'][:12]}... stored at save time", None))
                continue
            worst = float((chunk - torch.tensor(sample["chunk"], dtype=chunk.dtype)).abs().max())
            if not worst <= PI05_TOLERANCE:
                failures.append((sample, f"its action chunk differs from the stored one by up to {worst:.3g} "
                                         f"(tolerance {PI05_TOLERANCE:g})", None))
    _raise_first(directory, record, failures, "instruction")
    return record


# ---- files ----------------------------------------------------------------------------------
def write_golden(directory: str | Path, record: Mapping[str, Any],
                 tensors: Mapping[str, torch.Tensor] | None = None) -> None:
    """Write golden.safetensors (when there are tensors; its sha256 goes into the record) and golden.json."""
    from safetensors.torch import save_file

    directory = Path(directory)
    record = dict(record)
    if tensors:
        with atomic_path(directory / GOLDEN_TENSORS) as tmp:
            save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp), metadata={"format": GOLDEN_FORMAT})
        record["tensors_sha256"] = file_sha256(directory / GOLDEN_TENSORS)
    write_json_atomic(directory / GOLDEN_FILE, record)


SAMPLE_KEYS = {"tiny_vla": ("action_ids", "instruction", "instruction_ids", "observation"),
               "base_lm": ("next_ids", "prompt", "prompt_ids"),
               "tiny_pi05": ("chunk", "instruction", "prompt_ids", "observation", "noise_seed")}


def _read_record(directory: Path, kind: str) -> dict[str, Any]:
    path = directory / GOLDEN_FILE
    if not path.is_file():
        raise ModelError(f"{path} is missing: the directory cannot verify itself (saved by an older vla-steer?); "
                         "load it with verify=False, or write one in a trusted environment with "
                         f"`vla-steer inspect {directory} --write-golden`")
    record = read_json(path, "golden outputs")
    if not isinstance(record, dict) or record.get("format") != GOLDEN_FORMAT:
        raise ModelError(f"{path}: 'format' must be {GOLDEN_FORMAT!r}")
    if record.get("format_version") != GOLDEN_VERSION or record.get("kind") != kind:
        raise ModelError(f"{path}: format_version {record.get('format_version')!r}, kind {record.get('kind')!r}; "
                         f"expected {GOLDEN_VERSION} and {kind!r}")
    needed = SAMPLE_KEYS[kind]
    samples = record.get("samples")
    if not isinstance(samples, list) or not samples or any(
            not isinstance(s, dict) or any(k not in s for k in needed) for s in samples):
        raise ModelError(f"{path}: 'samples' must be a non-empty list of objects with {', '.join(needed)}")
    return record


def _read_tensors(directory: Path, record: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = directory / GOLDEN_TENSORS
    if not path.is_file():
        raise ModelError(f"{path} is missing: {directory / GOLDEN_FILE} stores its observations there")
    if record.get("tensors_sha256") not in (None, file_sha256(path)):
        raise ModelError(f"{path} is not the file {directory / GOLDEN_FILE} was written with (its sha256 differs)")
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError) as err:
        raise ModelError(f"{path}: not a readable safetensors file: {err}") from err
    keys = list(record.get("observation_keys", []))
    if sorted(tensors) != sorted(keys) or not _n_observations(tensors):
        raise ModelError(f"{path}: tensors {sorted(tensors)} with one row per observation; "
                         f"{directory / GOLDEN_FILE} expects {keys}")
    return tensors


def _raise_first(directory: Path, record: Mapping[str, Any], failures: list, text_key: str) -> None:
    if not failures:
        return
    sample, what, _ = failures[0]
    saved = record.get("written_with", {})
    raise ModelError(
        f"{directory / GOLDEN_FILE}: sample {sample.get('index')} ({text_key} {sample.get(text_key)!r}): {what} "
        f"({len(failures)} of {len(record['samples'])} samples differ; this sample's smallest logit margin at save "
        f"time: {sample.get('margin')}). {CAUSE}. Saved with {_versions(saved)}; running {_versions(environment())}")


# ---- one entry point for the CLI and the demo -------------------------------------------------
def verify_model_dir(path: str | Path) -> str:
    """Load a saved tiny-VLA or base-LM directory and recompute its golden outputs; a one-line
    summary, or ModelError (a directory vla-steer did not save has nothing to verify)."""
    from interp.models import resolve_model
    from interp.models.tiny_vla import TinyVLA, load_base_lm

    directory = resolve_model(path)
    if not directory.is_dir():
        raise ModelError(f"model directory not found: {directory}")
    if not (directory / MARKER_FILE).is_file():
        raise ModelError(f"{directory} was not saved by vla-steer (no {MARKER_FILE}): it has no golden outputs "
                         "to verify")
    kind = read_marker(directory)["kind"]
    if kind == "tiny_vla":
        record = verify_policy(TinyVLA.from_pretrained(directory, verify=False), directory)
    elif kind == "tiny_pi05":
        from interp.models.tiny_pi05 import load_pi05

        record = verify_pi05(load_pi05(directory, verify=False), directory)
    else:
        model, tokenizer = load_base_lm(directory, verify=False)
        record = verify_lm(model, tokenizer, directory)
    return (f"verified {directory}: {len(record['samples'])} of {len(record['samples'])} golden samples reproduced "
            f"({kind}; written with {_versions(record.get('written_with', {}))}, running {_versions(environment())})")


def write_model_dir_golden(path: str | Path, observations: str = "tabletop") -> str:
    """(Re)write the golden outputs of a saved directory from what it computes here and now
    (a tiny VLA's from ``observations``: "tabletop", rendered first frames of three tasks, or
    "synthetic"). Only for a trusted environment: it blesses whatever the installed packages compute."""
    from interp.models import resolve_model
    from interp.models.tiny_vla import TinyVLA, load_base_lm

    if observations not in ("tabletop", "synthetic"):
        raise ModelError(f"golden observations {observations!r}; expected 'tabletop' or 'synthetic'")
    directory = resolve_model(path)
    kind = read_marker(directory)["kind"]
    if kind == "tiny_vla":
        model = TinyVLA.from_pretrained(directory, verify=False)
        if observations == "tabletop":
            golden = make_policy_golden(model, tabletop_observations(model.config.image_size), all_task_instructions())
        else:
            golden = make_policy_golden(model)
        write_golden(directory, *golden)
    elif kind == "tiny_pi05":
        from interp.models.tiny_pi05 import load_pi05

        policy = load_pi05(directory, verify=False)
        chosen = tabletop_observations(policy.config.image_size) if observations == "tabletop" else None
        write_golden(directory, *make_pi05_golden(policy, chosen))
    else:
        model, tokenizer = load_base_lm(directory, verify=False)
        write_golden(directory, make_lm_golden(model, tokenizer))
    return f"wrote {directory / GOLDEN_FILE} ({kind}; {_versions(environment())})"
