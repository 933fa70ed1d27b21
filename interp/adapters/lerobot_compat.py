"""What it takes to run lerobot 0.6.1's ``PI05Policy`` / ``SmolVLAPolicy`` beside this toolkit.

Every workaround lives here, with the fact that forces it. Nothing edits a lerobot file; each
patch is undone on exit where it is a context manager. Checked with lerobot 0.6.1,
transformers 5.5.4, torch 2.13.0 CPU on Python 3.11 (``profiles/lerobot-0.6.1.in``).

1. :func:`install` (call before importing lerobot; idempotent):

   - PEP 695. lerobot 0.6.1 declares Python >= 3.12 and five of its files use 3.12-only syntax
     (first at ``lerobot/utils/io_utils.py:93``). On 3.11 an import hook rewrites exactly those
     snippets to their ``TypeVar`` / ``Generic`` equivalents as the modules load (``_PEP695``).
   - torchvision. lerobot imports torchvision eagerly (``lerobot/policies/__init__.py`` ->
     ``transforms/transforms.py``). PyPI's torchvision 0.28.0 is a CUDA build whose native ops
     never register beside torch 2.13.0 CPU, so ``torchvision/_meta_registrations.py`` raises
     ``operator torchvision::nms does not exist``. Its two registration modules are pre-seeded
     as empty modules; pi0.5, SmolVLA and dataset reading call no native torchvision op.

2. :func:`tiny_pi05` (only to build a small PI05Policy; real checkpoints need none of it):
   ``PI05Config`` accepts only the ``gemma_300m`` / ``gemma_2b`` variants, and
   ``PaliGemmaWithExpertModel`` hard-codes a 257152-token vocabulary, SigLIP-So400m's
   intermediate size and ``projection_dim = 2048`` (the knowledge expert's width). The patch
   replaces ``get_gemma_config`` and shrinks the SigLIP / vocabulary / projection config just
   before the PaliGemma and expert models are built. ``num_heads`` stays 8:
   ``compute_layer_complete`` reshapes with a literal ``8``; both experts share heads, kv heads
   and head_dim because their attention is computed jointly.

3. :func:`paligemma_tokenizer`: ``make_pi05_pre_post_processors`` hard-codes the hub id
   ``google/paligemma-3b-pt-224``; the patch hands its tokenizer step a tokenizer object instead.
"""

from __future__ import annotations

import functools
import importlib.abc
import importlib.machinery
import sys
import types
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from vla_steer.errors import ModelError

#: The version these workarounds were checked against.
LEROBOT_VERSION = "0.6.1"

#: module -> (Python 3.12 snippet, Python 3.11 equivalent): lerobot 0.6.1's PEP 695 syntax.
_PEP695: dict[str, tuple[tuple[str, str], ...]] = {
    "lerobot.utils.io_utils": (
        (
            "def deserialize_json_into_object[T: JsonLike](fpath: Path, obj: T) -> T:",
            "from typing import TypeVar as _TypeVar\nT = _TypeVar('T', bound=JsonLike)\n\n\n"
            "def deserialize_json_into_object(fpath: Path, obj: T) -> T:",
        ),
    ),
    "lerobot.processor.pipeline": (
        (
            "from typing import Any, TypedDict, TypeVar, cast",
            "from typing import Any, Generic, TypedDict, TypeVar, cast",
        ),
        (
            "class DataProcessorPipeline[TInput, TOutput](HubMixin):",
            "class DataProcessorPipeline(HubMixin, Generic[TInput, TOutput]):",
        ),
    ),
    "lerobot.datasets.streaming_dataset": (
        ("from typing import Literal", "from typing import Generic, Literal, TypeVar\n\nT = TypeVar('T')"),
        ("class Backtrackable[T]:", "class Backtrackable(Generic[T]):"),
    ),
    "lerobot.datasets.aggregate": (
        ("type FeatureDict = ", "FeatureDict = "),
        ("type ChunkFile = ", "ChunkFile = "),
        ("type VideoIndexState = ", "VideoIndexState = "),
    ),
    "lerobot.motors.motors_bus": (("type NameOrID = ", "NameOrID = "), ("type Value = ", "Value = ")),
}

#: torchvision modules whose import registers native ops (absent from a CUDA build beside CPU torch).
_TORCHVISION_REGISTRATIONS = ("torchvision._meta_registrations", "torchvision._autograd_registrations")


class _Pep695Loader(importlib.machinery.SourceFileLoader):
    """Compiles one lerobot module from its source with the 3.12-only snippets rewritten."""

    def get_code(self, fullname: str) -> types.CodeType:
        source = self.get_data(self.path).decode("utf-8")
        for old, new in _PEP695[fullname]:
            if old not in source:
                raise ModelError(
                    f"{self.path}: expected the Python 3.12 snippet {old!r} of lerobot {LEROBOT_VERSION}; "
                    "this lerobot differs, so the rewrite for Python 3.11 does not apply"
                )
            source = source.replace(old, new, 1)
        return compile(source, self.path, "exec", dont_inherit=True)


class _Pep695Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname: str, path: Any, target: Any = None) -> importlib.machinery.ModuleSpec | None:
        if fullname not in _PEP695:
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is not None and spec.origin and spec.origin.endswith(".py"):
            spec.loader = _Pep695Loader(fullname, spec.origin)
        return spec


def install() -> None:
    """Make ``import lerobot`` work here: the PEP 695 rewrite (Python < 3.12 only) and the empty
    torchvision registration modules. Idempotent."""
    if sys.version_info < (3, 12) and not any(isinstance(f, _Pep695Finder) for f in sys.meta_path):
        sys.meta_path.insert(0, _Pep695Finder())
    seed_torchvision_registrations()


def seed_torchvision_registrations() -> None:
    """Let PyPI's CUDA-built torchvision import beside CPU torch (lerobot's, and timm's for OpenVLA's
    backbone): its native-op registration modules become empty ones; no native op is then usable."""
    for name in _TORCHVISION_REGISTRATIONS:
        sys.modules.setdefault(name, types.ModuleType(name))


@contextmanager
def _patched(module: Any, **values: Any) -> Iterator[None]:
    saved = {name: getattr(module, name) for name in values}
    for name, value in values.items():
        setattr(module, name, value)
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(module, name, value)


@contextmanager
def tiny_pi05(
    width: int = 64,
    expert_width: int = 32,
    depth: int = 2,
    vocab_size: int = 400,
    head_dim: int = 8,
    vision_width: int = 32,
    vision_layers: int = 1,
    patch_size: int = 14,
) -> Iterator[None]:
    """Inside this block ``PI05Policy(config)`` builds a small model: a ``width``-wide knowledge
    expert and an ``expert_width``-wide action expert, ``depth`` layers each, 8 heads of
    ``head_dim`` (one kv head), a ``vocab_size``-token vocabulary (the image token is the last id)
    and a one-``vision_layers`` SigLIP of ``vision_width`` with ``patch_size`` pixel patches."""
    install()
    import lerobot.policies.pi05.modeling_pi05 as pi05

    sizes = {
        "gemma_2b": pi05.GemmaConfig(width, depth, 2 * width, 8, 1, head_dim),
        "gemma_300m": pi05.GemmaConfig(expert_width, depth, 2 * expert_width, 8, 1, head_dim),
    }
    real_paligemma, real_expert = pi05.PaliGemmaForConditionalGenerationWithPiGemma, pi05.PiGemmaForCausalLM

    def gemma_config(variant: str) -> Any:
        if variant not in sizes:
            raise ModelError(f"tiny_pi05: unknown Gemma variant {variant!r}; expected one of: {', '.join(sizes)}")
        return sizes[variant]

    def paligemma(config: Any) -> Any:
        vision = config.vision_config
        vision.hidden_size, vision.num_hidden_layers, vision.num_attention_heads = vision_width, vision_layers, 2
        vision.intermediate_size, vision.patch_size = 2 * vision_width, patch_size
        vision.projection_dim = config.projection_dim = config.hidden_size = config.text_config.hidden_size
        config.text_config.num_image_tokens = (vision.image_size // patch_size) ** 2
        config.text_config.vocab_size = config._vocab_size = vocab_size
        config.image_token_index = vocab_size - 1
        return real_paligemma(config=config)

    def expert(config: Any) -> Any:
        config.vocab_size = vocab_size
        return real_expert(config=config)

    with _patched(
        pi05,
        get_gemma_config=gemma_config,
        PiGemmaForCausalLM=expert,
        PaliGemmaForConditionalGenerationWithPiGemma=paligemma,
    ):
        yield


@contextmanager
def paligemma_tokenizer(tokenizer: Any) -> Iterator[None]:
    """Inside this block ``make_pi05_pre_post_processors`` tokenizes with ``tokenizer`` (an HF
    tokenizer object) instead of loading ``google/paligemma-3b-pt-224`` from the hub."""
    install()
    import lerobot.policies.pi05.processor_pi05 as processor

    step = functools.partial(_tokenizer_step, processor.TokenizerProcessorStep, tokenizer)
    with _patched(processor, TokenizerProcessorStep=step):
        yield


def _tokenizer_step(step_class: Any, tokenizer: Any, **kwargs: Any) -> Any:
    kwargs.pop("tokenizer_name", None)
    return step_class(tokenizer=tokenizer, **kwargs)
