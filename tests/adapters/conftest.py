"""Small real models and tokenizers for the adapter tests (built locally, nothing downloaded)."""
from __future__ import annotations

import pytest
import torch
from tokenizers import Tokenizer
from tokenizers.models import WordLevel
from tokenizers.pre_tokenizers import Whitespace
from tokenizers.processors import TemplateProcessing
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
        vocab_size=vocab_size, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
        num_attention_heads=2, num_key_value_heads=1, max_position_embeddings=256,
        bos_token_id=1, eos_token_id=2, pad_token_id=0, **overrides,
    )
    return LlamaForCausalLM(config).eval()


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
