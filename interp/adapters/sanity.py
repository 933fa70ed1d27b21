"""``vla-steer inspect --sanity MODEL``: does the wrapped model compute what the toolkit assumes?

Old remote code on a new transformers can load, run and still be wrong without a word (OpenVLA on
transformers >= 4.50: an empty cache where ``None`` was expected, the prompt sliced at step 0,
``pixel_values`` never consumed, the same action for every image). Each check here is named and
measured against a second computation:

``image``         actions for an all-black and an all-white frame differ
``instruction``   actions for two different instructions on the same frame differ
``cache``         KV-cached greedy decoding equals decoding that recomputes the whole sequence
``hooks``         a capture sees one prefill pass over the prompt, then one-token decode steps
``value_vectors`` every layer's value vectors are ``[d_ffn, d_model]`` beside a ``[vocab, d_model]``
                  unembedding, and (not ``cheap``) a few of them project onto the vocabulary

A check that does not apply (a text-only model has no image) is reported as skipped, with why.
``cheap=True`` (what ``evaluate`` and ``experiment run`` do before the first episode of any
non-embedded model) leaves out the hooks check and the projection.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from interp.hooks import Site, capture
from interp.protocol import ModelInputs, VLAAdapter
from interp.value_vectors import stream_topk
from vla_steer.errors import ModelError

INSTRUCTIONS = ("open the top drawer of the cabinet", "put the bowl on the plate")
DECODE_TOKENS = 3
PROJECTED_ROWS = 4
#: Adapters of the embedded models, whose saved golden outputs are recomputed on every load instead.
EMBEDDED_ADAPTERS = ("tiny_vla",)


@dataclass(frozen=True)
class CheckResult:
    name: str
    status: str  # "ok", "failed" or "skipped"
    detail: str

    def line(self) -> str:
        return f"{self.status:<8} {self.name:<14} {self.detail}"


@dataclass(frozen=True)
class SanityReport:
    model: str
    results: tuple[CheckResult, ...]

    @property
    def failed(self) -> list[str]:
        return [r.name for r in self.results if r.status == "failed"]

    @property
    def skipped(self) -> list[str]:
        return [r.name for r in self.results if r.status == "skipped"]

    def text(self) -> str:
        ran = len(self.results) - len(self.skipped)
        if self.failed:
            verdict = f"FAILED: {', '.join(self.failed)}"
        elif self.skipped:  # what was not checked is not vouched for: no pass
            verdict = (
                f"incomplete, not a pass: {', '.join(self.skipped)} not checked (why above); "
                f"the {ran} checks that ran passed"
            )
        else:
            verdict = "all checks that apply passed"
        return "\n".join([f"sanity of {self.model}", *(r.line() for r in self.results), verdict])


class _Skip(Exception):
    """A check that does not apply to this adapter (the reason is its message)."""


# ---- the checks -------------------------------------------------------------------------------
def _observation(adapter: VLAAdapter, value: int) -> Mapping[str, Any]:
    observation = adapter.blank_observation(value)
    if observation is None:
        raise _Skip(f"the {adapter.name} adapter takes no camera frames (text-only, or its policy reads them)")
    return observation


def _act(adapter: VLAAdapter, observation: Mapping[str, Any], instruction: str) -> np.ndarray:
    return np.asarray(adapter.act(observation, instruction), dtype=np.float64)


def _differ(first: np.ndarray, second: np.ndarray, what: str) -> tuple[bool, str]:
    gap = float(np.max(np.abs(first - second)))
    if gap > 0:
        return True, f"actions differ for {what} (max |difference| {gap:.4g})"
    return False, f"the same action {np.round(first, 4).tolist()} for {what}: the model ignores them"


def check_image(adapter: VLAAdapter) -> tuple[bool, str]:
    black = _act(adapter, _observation(adapter, 0), INSTRUCTIONS[0])
    white = _act(adapter, _observation(adapter, 255), INSTRUCTIONS[0])
    return _differ(black, white, "a black and a white frame")


def check_instruction(adapter: VLAAdapter) -> tuple[bool, str]:
    frame = _observation(adapter, 128)
    first, second = (_act(adapter, frame, text) for text in INSTRUCTIONS)
    return _differ(first, second, f"instructions {INSTRUCTIONS[0]!r} and {INSTRUCTIONS[1]!r}")


def _prompt_inputs(adapter: VLAAdapter) -> ModelInputs:
    """The prefill of the first instruction (on a gray frame where the adapter builds one)."""
    observation = adapter.blank_observation(128)
    return (
        adapter.build_inputs(INSTRUCTIONS[0], observation)
        if observation is not None
        else adapter.build_inputs(INSTRUCTIONS[0])
    )


@torch.no_grad()
def uncached_decode(adapter: VLAAdapter, inputs: ModelInputs, n_tokens: int) -> list[int]:
    """Greedy decoding that runs the whole sequence again for every token (no KV cache)."""
    embeds, mask, tokens = inputs.inputs_embeds, inputs.attention_mask, []
    for _ in range(n_tokens):
        logits = adapter.forward(ModelInputs(embeds, mask, inputs.input_ids))
        next_id = logits[:, -1].argmax(dim=-1, keepdim=True)
        tokens.append(int(next_id))
        embeds = torch.cat([embeds, adapter.embed_tokens(next_id).to(embeds.dtype)], dim=1)
        mask = torch.cat([mask, torch.ones_like(mask[:, :1])], dim=1)
    return tokens


def check_cache(adapter: VLAAdapter) -> tuple[bool, str]:
    inputs = _prompt_inputs(adapter)
    cached = adapter.greedy_decode(inputs, DECODE_TOKENS)
    full = uncached_decode(adapter, inputs, DECODE_TOKENS)
    if cached == full:
        return True, f"cached and uncached greedy decoding agree on {DECODE_TOKENS} tokens {cached}"
    return False, f"KV-cached decoding gives {cached}, recomputing the sequence gives {full}"


def check_hooks(adapter: VLAAdapter) -> tuple[bool, str]:
    inputs = _prompt_inputs(adapter)
    site = Site("resid", adapter.n_layers - 1)
    with capture(adapter, [site], positions="all", phase="every_step") as cap:
        adapter.greedy_decode(inputs, DECODE_TOKENS)
    seen = [(r.info.phase, r.info.offset, int(r.positions.numel())) for r in cap.for_site(site)]
    length = inputs.seq_len
    expected = [("prefill", 0, length)] + [("decode", length + k, 1) for k in range(DECODE_TOKENS - 1)]
    if seen == expected:
        return True, f"prefill over {length} positions, then {DECODE_TOKENS - 1} one-token decode steps"
    return False, f"passes seen as (phase, offset, positions) {seen}; expected {expected}"


def _value_vector_problems(adapter: VLAAdapter) -> list[str]:
    problems = []
    for name, group in adapter.layer_groups.items():
        for layer in group.layers:
            shape = list(adapter.value_vector_matrix(layer, name).shape)
            if shape != [group.d_ffn, group.d_model]:
                problems.append(f"{name} layer {layer} value vectors {shape}, expected {[group.d_ffn, group.d_model]}")
    width, d_model = int(adapter.unembedding().shape[1]), adapter.d_model
    if width != d_model:
        problems.append(f"unembedding {list(adapter.unembedding().shape)}: expected width d_model {d_model}")
    return problems


def _shapes_line(adapter: VLAAdapter) -> str:
    groups = ", ".join(f"{n} {g.n_layers} x [{g.d_ffn}, {g.d_model}]" for n, g in adapter.layer_groups.items())
    return f"value vectors {groups}; unembedding {list(adapter.unembedding().shape)}"


def check_value_vector_shapes(adapter: VLAAdapter) -> tuple[bool, str]:
    problems = _value_vector_problems(adapter)
    return (False, "; ".join(problems)) if problems else (True, _shapes_line(adapter))


def check_value_vectors(adapter: VLAAdapter) -> tuple[bool, str]:
    """The shapes, then the top-5 vocabulary tokens of a few value vectors of the last layer."""
    ok, detail = check_value_vector_shapes(adapter)
    if not ok:
        return ok, detail
    unembedding = adapter.unembedding()
    vectors = adapter.value_vector_matrix(adapter.n_layers - 1)[:PROJECTED_ROWS]
    logits, ids = stream_topk(vectors.to(unembedding.device), unembedding, k=5)
    if list(ids.shape) != [len(vectors), 5] or not bool(torch.isfinite(logits).all()):
        return (
            False,
            f"projecting {len(vectors)} value vectors gave ids {list(ids.shape)}, logits finite: "
            f"{bool(torch.isfinite(logits).all())}; expected [{len(vectors)}, 5], finite",
        )
    return True, f"{detail}; {len(vectors)} of them project onto the vocabulary"


Check = Callable[[VLAAdapter], tuple[bool, str]]
#: What evaluate / experiment run do before the first episode: no hooks, no projection.
CHEAP_CHECKS: dict[str, Check] = {
    "image": check_image,
    "instruction": check_instruction,
    "cache": check_cache,
    "value_vectors": check_value_vector_shapes,
}
CHECKS: dict[str, Check] = {**CHEAP_CHECKS, "hooks": check_hooks, "value_vectors": check_value_vectors}


def _run_one(name: str, check: Check, adapter: VLAAdapter) -> CheckResult:
    try:
        ok, detail = check(adapter)
    except _Skip as skip:
        return CheckResult(name, "skipped", str(skip))
    except (ModelError, RuntimeError, ValueError, TypeError, IndexError) as err:  # a check that cannot run failed
        return CheckResult(name, "failed", f"{type(err).__name__}: {' '.join(str(err).split())}")
    return CheckResult(name, "ok" if ok else "failed", detail)


def run_sanity(adapter: VLAAdapter, model: str = "", cheap: bool = False) -> SanityReport:
    """Every check of :data:`CHECKS` (``cheap``: of :data:`CHEAP_CHECKS`), in order."""
    chosen = CHEAP_CHECKS if cheap else CHECKS
    results = tuple(_run_one(name, check, adapter) for name, check in chosen.items())
    return SanityReport(model or type(adapter.module).__name__, results)


def require_sane(adapter: VLAAdapter, model: str = "") -> SanityReport | None:
    """The cheap checks before the first episode of a non-embedded model: ModelError naming each
    failed check (the embedded models are checked by their golden outputs instead; None for them)."""
    if adapter.name in EMBEDDED_ADAPTERS:
        return None
    report = run_sanity(adapter, model, cheap=True)
    if report.failed:
        details = "; ".join(f"{r.name}: {r.detail}" for r in report.results if r.status == "failed")
        raise ModelError(
            f"{report.model} fails the sanity check ({', '.join(report.failed)}): {details} "
            f"(run `vla-steer inspect --sanity {model or 'MODEL'}` for the full report)"
        )
    return report
