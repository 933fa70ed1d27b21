"""Small real models and tokenizers for the adapter tests (built locally, nothing downloaded)."""

from __future__ import annotations

import pytest
import torch
from tokenizers import Tokenizer
from tokenizers.models import WordLevel
from tokenizers.pre_tokenizers import Whitespace
from tokenizers.processors import TemplateProcessing
from torch import nn
from transformers import LlamaConfig, LlamaForCausalLM, PreTrainedTokenizerFast

PROMPT_WORDS = (
    "In What action should the robot take to open close the drawer pick up bowl ? Out : "
    "Task , State ; Action quickly slowly"
).split()


def word_tokenizer(size: int, extra_words: tuple[str, ...] = ()) -> PreTrainedTokenizerFast:
    """A WordLevel tokenizer of exactly ``size`` ids that prepends ``<s>`` (id 1) like Llama's."""
    vocab: dict[str, int] = {"<unk>": 0, "<s>": 1, "</s>": 2}
    for word in (*PROMPT_WORDS, *extra_words):
        vocab.setdefault(word, len(vocab))
    filler = 0
    while len(vocab) < size:
        vocab.setdefault(f"w{filler}", len(vocab))
        filler += 1
    backend = Tokenizer(WordLevel(vocab, unk_token="<unk>"))
    backend.pre_tokenizer = Whitespace()
    backend.post_processor = TemplateProcessing(single="<s> $A", special_tokens=[("<s>", 1)])
    return PreTrainedTokenizerFast(tokenizer_object=backend, bos_token="<s>", eos_token="</s>", unk_token="<unk>")


def tiny_llama(vocab_size: int, seed: int = 0, **overrides: int) -> LlamaForCausalLM:
    torch.manual_seed(seed)
    config = LlamaConfig(
        vocab_size=vocab_size,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=1,
        max_position_embeddings=256,
        bos_token_id=1,
        eos_token_id=2,
        pad_token_id=0,
        **overrides,
    )
    return LlamaForCausalLM(config).eval()


class PatchBackbone(nn.Module):
    """Stands in for OpenVLA's fused DINO+SigLIP backbone: pixels -> [1, P, 24] patch features."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, 24, kernel_size=8, stride=8)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.conv(pixel_values).flatten(2).transpose(1, 2)


class OpenVLALike(nn.Module):
    """OpenVLA's attribute layout: vision_backbone, projector, language_model (a Llama)."""

    def __init__(self, language_model: nn.Module, backbone: nn.Module | None = None) -> None:
        super().__init__()
        self.vision_backbone = backbone if backbone is not None else PatchBackbone()
        self.projector = nn.Linear(24, 32)
        self.language_model = language_model


def openvla_like(
    backbone: nn.Module | None = None, language_model: nn.Module | None = None, lm_seed: int = 0, seed: int = 3
) -> OpenVLALike:
    """A small OpenVLA-shaped model: a 32064-id Llama (32000 base ids padded to a multiple of 64,
    as in OpenVLA; ``lm_seed``) whose LM head keeps only the 256 action rows, so greedy tokens are
    action bins, and a backbone and projector drawn from ``seed``."""
    lm = language_model if language_model is not None else tiny_llama(32064, seed=lm_seed)
    with torch.no_grad():
        keep = torch.zeros(lm.lm_head.weight.shape[0], dtype=torch.bool)
        keep[31744:32000] = True
        lm.lm_head.weight[~keep] = 0.0
    torch.manual_seed(seed)
    return OpenVLALike(lm, backbone).eval()


@pytest.fixture(scope="session")
def make_openvla():
    """The :func:`openvla_like` factory."""
    return openvla_like


@pytest.fixture(scope="session")
def patch_backbone_class() -> type[nn.Module]:
    """:class:`PatchBackbone`, e.g. for its source in a remote-code stand-in's modeling file."""
    return PatchBackbone


@pytest.fixture(scope="session")
def small_tokenizer() -> PreTrainedTokenizerFast:
    return word_tokenizer(128)


@pytest.fixture(scope="session")
def make_tokenizer():
    """The :func:`word_tokenizer` factory (helpers are shared as fixtures, not imports)."""
    return word_tokenizer


@pytest.fixture(scope="session")
def make_llama():
    """The :func:`tiny_llama` factory."""
    return tiny_llama
