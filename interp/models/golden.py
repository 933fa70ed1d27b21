"""Golden outputs: a saved model directory that can tell whether it still computes what it did.

Saving writes, next to the weights, a few inputs and the token ids the model produced for them;
loading recomputes them and raises :class:`ModelError` at the first sample that differs. That
catches what no shape check can: a dependency that changed the numerics, or a call argument that
some transformers release drops without a word (a dropped KV cache makes cached decoding see one
token and no context, and a policy's actions garbage).

Files (both human-openable)::

    golden.json          which inputs, the ids produced at save time, the smallest logit margin of
                         each sample, and the package versions that wrote them
    golden.safetensors   a policy's stored observations: one uint8 tensor [N, H, W, 3] per camera
                         key (``agentview_image``, ...) and ``robot_states`` [N, 9] float64

This module holds what every kind shares: the file format, the candidate inputs, choosing samples
by margin, and reporting the first sample that differs. What a sample is, and how it is
recomputed, lives beside each model (``interp.models.tiny_vla.golden``: the tiny VLA and the base
LM; ``interp.models.tiny_pi05.golden``: the tiny pi0.5).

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

from interp.hf_compat import transformers_version
from interp.models.io import read_json
from rollouts import tasks as T
from rollouts.env import TabletopEnv
from vla_steer.errors import ModelError
from vla_steer.files import atomic_path, file_sha256, toolkit_version, write_json_atomic

GOLDEN_FILE, GOLDEN_TENSORS = "golden.json", "golden.safetensors"
GOLDEN_FORMAT, GOLDEN_VERSION = "vla-steer golden outputs", 1
N_OBSERVATIONS = 3  # stored observations (3 x 2 cameras x 64x64x3 uint8 = 72 KiB for the default)
N_SAMPLES = 6  # samples kept from the candidate pool
CAUSE = (
    "The model no longer computes what it computed when it was saved; typical causes: a dependency changed "
    "numerics, or a call argument is being dropped (e.g. by another transformers version)"
)


def environment() -> dict[str, str]:
    """The versions that decide a model's numerics."""
    import tokenizers

    return {
        "vla_steer": toolkit_version(),
        "transformers": transformers_version(),
        "torch": torch.__version__,
        "tokenizers": tokenizers.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def versions_text(env: Mapping[str, Any]) -> str:
    return ", ".join(f"{k} {env.get(k, '?')}" for k in ("transformers", "torch", "tokenizers"))


@contextmanager
def evaluating(module: nn.Module) -> Iterator[None]:
    """Eval mode and no autograd for the duration; the caller's training mode is restored."""
    was_training = module.training
    module.eval()
    try:
        with torch.inference_mode():
            yield
    finally:
        module.train(was_training)


def margin(logits: torch.Tensor, chosen: Sequence[int], offset: int = 0) -> float:
    """Smallest ``logit[chosen] - max(other logits)`` over steps; logits (steps, V) over ids offset.."""
    logits = logits.double()
    index = torch.as_tensor([c - offset for c in chosen])
    picked = logits.gather(1, index[:, None])[:, 0]
    others = logits.scatter(1, index[:, None], float("-inf")).max(dim=1).values
    return float((picked - others).min())


def select_by_margin(margins: Sequence[float], n: int, what: str) -> list[int]:
    """The ``n`` candidates with the largest margins, in candidate order; ModelError when fewer than
    ``n`` agree between the cached decode and the full forward (margin <= 0)."""
    order = sorted(range(len(margins)), key=lambda i: -margins[i])[:n]
    bad = sum(m <= 0 for m in margins)
    if len(order) < n or any(margins[i] <= 0 for i in order):
        raise ModelError(
            f"refusing to write golden outputs: the KV-cached decode and a full forward of the {what} disagree "
            f"on {bad} of {len(margins)} candidate inputs, so this environment ({versions_text(environment())}) "
            "does not compute the model correctly (is the KV cache argument reaching the decoder?)"
        )
    return sorted(order)


# ---- candidate inputs -------------------------------------------------------------------------
def default_instructions() -> list[str]:
    return [
        T.instruction_for(task, style)
        for task, style in (
            ("open_drawer", ""),
            ("stove_on", "quickly"),
            ("bowl_on_plate", ""),
            ("close_drawer", "slowly"),
        )
    ]


def all_task_instructions() -> list[str]:
    """Every tabletop task instruction in every style, as the env phrases it."""
    return [T.instruction_for(task, style) for task in T.TASKS for style in T.styles_for(task)]


def blocky_image(rng: np.random.Generator, size: int) -> np.ndarray:
    """A seeded random uint8 image ``[size, size, 3]`` of 8 x 8 uniform blocks."""
    block = max(1, size // 8)
    coarse = rng.integers(0, 256, (-(-size // block),) * 2 + (3,), dtype=np.uint8)
    return np.kron(coarse, np.ones((block, block, 1), np.uint8))[:size, :size]


def tabletop_observations(image_size: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """First observations of three tabletop tasks (drawer, stove, bowl), rendered at ``image_size``."""
    out = []
    for k, task in enumerate(("open_drawer", "stove_on", "bowl_on_plate")):
        env = TabletopEnv(task, image_size=image_size)
        try:
            obs, _ = env.reset(seed=seed + k)
        finally:
            env.close()
        out.append(obs)
    return out


# ---- records ----------------------------------------------------------------------------------
def observation_tensors(
    observations: Sequence[Mapping[str, Any]], used: Sequence[int], keys: Sequence[str], state_key: str
) -> dict[str, torch.Tensor]:
    """golden.safetensors of observations ``used``: uint8 camera images, the float64 state."""
    stacked = {key: torch.as_tensor(np.stack([np.asarray(observations[j][key]) for j in used])) for key in keys}
    return {k: v.to(torch.float64) if k == state_key else v.to(torch.uint8) for k, v in stacked.items()}


def observation_record(kind: str, keys: Sequence[str], samples: list[dict], **extra: Any) -> dict[str, Any]:
    """golden.json content of a policy whose samples name stored observations."""
    return {
        "format": GOLDEN_FORMAT,
        "format_version": GOLDEN_VERSION,
        "kind": kind,
        "written_with": environment(),
        "tensors": GOLDEN_TENSORS,
        **extra,
        "observation_keys": list(keys),
        "samples": samples,
    }


def text_record(kind: str, samples: list[dict], **extra: Any) -> dict[str, Any]:
    """golden.json content of a model whose samples are text only (no golden.safetensors)."""
    return {
        "format": GOLDEN_FORMAT,
        "format_version": GOLDEN_VERSION,
        "kind": kind,
        "written_with": environment(),
        **extra,
        "samples": samples,
    }


def stored_observations(directory: Path, kind: str) -> tuple[dict[str, Any], list[dict[str, np.ndarray]]]:
    """The golden record of a policy directory and the observations its tensors hold."""
    record = read_record(directory, kind)
    tensors = _read_tensors(directory, record)
    return record, [{k: t[i].numpy() for k, t in tensors.items()} for i in range(_n_observations(tensors))]


def sample_observation(observations: list[dict], sample: Mapping[str, Any], directory: Path) -> dict:
    """The stored observation a sample names (ModelError naming both files when it names none)."""
    j = sample.get("observation")
    if not isinstance(j, int) or not 0 <= j < len(observations):
        raise ModelError(
            f"{directory / GOLDEN_FILE}: sample {sample.get('index')} names observation {j!r}; "
            f"{directory / GOLDEN_TENSORS} holds {len(observations)}"
        )
    return observations[j]


def compare_passes(
    failures: list, sample: Mapping, expected: list[int], what: str, passes: Sequence[tuple[str, list[int]]]
) -> None:
    """Record the first decoding path whose ids differ from the stored ones (one failure per sample)."""
    for path, got in passes:
        if got != expected:
            failures.append((sample, f"{path} gives {what} {got}, not the {expected} stored at save time", got))
            return


def _n_observations(tensors: Mapping[str, torch.Tensor]) -> int:
    sizes = {int(t.shape[0]) for t in tensors.values()}
    return sizes.pop() if len(sizes) == 1 else 0


# ---- files ----------------------------------------------------------------------------------
def write_golden(
    directory: str | Path, record: Mapping[str, Any], tensors: Mapping[str, torch.Tensor] | None = None
) -> None:
    """Write golden.safetensors (when there are tensors; its sha256 goes into the record) and golden.json."""
    from safetensors.torch import save_file

    directory = Path(directory)
    record = dict(record)
    if tensors:
        with atomic_path(directory / GOLDEN_TENSORS) as tmp:
            save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp), metadata={"format": GOLDEN_FORMAT})
        record["tensors_sha256"] = file_sha256(directory / GOLDEN_TENSORS)
    write_json_atomic(directory / GOLDEN_FILE, record)


SAMPLE_KEYS = {
    "tiny_vla": ("action_ids", "instruction", "instruction_ids", "observation"),
    "base_lm": ("next_ids", "prompt", "prompt_ids"),
    "tiny_pi05": ("chunk", "instruction", "prompt_ids", "observation", "noise_seed"),
}


def read_record(directory: Path, kind: str) -> dict[str, Any]:
    """golden.json of ``directory``, checked to be of ``kind`` with well-formed samples (ModelError naming it)."""
    path = directory / GOLDEN_FILE
    if not path.is_file():
        raise ModelError(
            f"{path} is missing: the directory cannot verify itself (saved by an older vla-steer?); "
            "load it with verify=False, or write one in a trusted environment with "
            f"`vla-steer inspect --model {directory} --write-golden`"
        )
    record = read_json(path, "golden outputs")
    if not isinstance(record, dict) or record.get("format") != GOLDEN_FORMAT:
        raise ModelError(f"{path}: 'format' must be {GOLDEN_FORMAT!r}")
    if record.get("format_version") != GOLDEN_VERSION or record.get("kind") != kind:
        raise ModelError(
            f"{path}: format_version {record.get('format_version')!r}, kind {record.get('kind')!r}; "
            f"expected {GOLDEN_VERSION} and {kind!r}"
        )
    needed = SAMPLE_KEYS[kind]
    samples = record.get("samples")
    if (
        not isinstance(samples, list)
        or not samples
        or any(not isinstance(s, dict) or any(k not in s for k in needed) for s in samples)
    ):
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
        raise ModelError(
            f"{path}: tensors {sorted(tensors)} with one row per observation; {directory / GOLDEN_FILE} expects {keys}"
        )
    return tensors


def raise_first(directory: Path, record: Mapping[str, Any], failures: list, text_key: str) -> None:
    """ModelError naming the first failing sample (and how many failed), or nothing when none did."""
    if not failures:
        return
    sample, what, _ = failures[0]
    saved = record.get("written_with", {})
    raise ModelError(
        f"{directory / GOLDEN_FILE}: sample {sample.get('index')} ({text_key} {sample.get(text_key)!r}): {what} "
        f"({len(failures)} of {len(record['samples'])} samples differ; this sample's smallest logit margin at save "
        f"time: {sample.get('margin')}). {CAUSE}. Saved with {versions_text(saved)}; "
        f"running {versions_text(environment())}"
    )
