"""Small real models behind the adapter protocol, for the hook, value-vector and cluster tests.

The tokenizer and Llama builders and the OpenVLA-layout module are the adapter tests' own
(tests/adapters/conftest.py, loaded by path: conftest helpers are not importable packages).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch
from torch import nn
from transformers import GemmaConfig, GemmaForCausalLM, GPT2Config, GPT2LMHeadModel

from interp.adapters import HFCausalLMAdapter, OpenVLAAdapter

ADAPTER_TESTS = Path(__file__).resolve().parents[1] / "adapters"
CONCEPT_WORDS = ("fast", "slow", "up", "down", "quick", "rapid", "high", "low")
VOCAB = 128


def _load(name: str, path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_ADAPTER_HELPERS = _load("_adapter_test_helpers", ADAPTER_TESTS / "conftest.py")
_OPENVLA_HELPERS = _load("_openvla_test_helpers", ADAPTER_TESTS / "test_adapter_openvla.py")  # Q01, Q99, MASK
word_tokenizer = _ADAPTER_HELPERS.word_tokenizer
tiny_llama = _ADAPTER_HELPERS.tiny_llama


def build_family(family: str) -> nn.Module:
    """A 2-layer, d_model 32, d_ffn 64 model of a real HF class."""
    torch.manual_seed(1)
    if family == "llama":
        return tiny_llama(VOCAB, seed=1)
    if family == "gemma":
        return GemmaForCausalLM(
            GemmaConfig(
                vocab_size=VOCAB,
                hidden_size=32,
                intermediate_size=64,
                num_hidden_layers=2,
                num_attention_heads=2,
                num_key_value_heads=1,
                head_dim=16,
                bos_token_id=1,
                eos_token_id=2,
                pad_token_id=0,
            )
        ).eval()
    config = GPT2Config(
        vocab_size=VOCAB, n_embd=32, n_layer=2, n_head=2, n_inner=64, n_positions=64, bos_token_id=1, eos_token_id=2
    )
    return GPT2LMHeadModel(config).eval()


def openvla_module(seed: int = 3) -> nn.Module:
    """OpenVLA's attribute layout; only action rows of the LM head are non-zero (greedy = action bins)."""
    return _ADAPTER_HELPERS.openvla_like(lm_seed=seed, seed=seed)


@pytest.fixture(scope="session")
def concept_tokenizer():
    return word_tokenizer(VOCAB, CONCEPT_WORDS)


@pytest.fixture(scope="session", params=["llama", "gemma", "gpt2"])
def hf_adapter(request, concept_tokenizer) -> HFCausalLMAdapter:
    return HFCausalLMAdapter(build_family(request.param), concept_tokenizer)


@pytest.fixture(scope="session")
def llama_adapter(concept_tokenizer) -> HFCausalLMAdapter:
    return HFCausalLMAdapter(build_family("llama"), concept_tokenizer)


@pytest.fixture(scope="session")
def openvla_adapter() -> OpenVLAAdapter:
    h = _OPENVLA_HELPERS
    stats = {"q01": h.Q01.tolist(), "q99": h.Q99.tolist(), "mask": h.MASK.tolist()}
    return OpenVLAAdapter(openvla_module(), word_tokenizer(32000, CONCEPT_WORDS), stats, image_key="agentview_image")


@pytest.fixture(scope="session")
def vla_observation() -> dict[str, np.ndarray]:
    return {"agentview_image": np.random.default_rng(0).integers(0, 256, size=(32, 32, 3), dtype=np.uint8)}


@pytest.fixture(params=["llama", "gemma", "gpt2", "openvla"])
def any_adapter(request, concept_tokenizer, openvla_adapter, vla_observation):
    """(adapter, observation or None) over every adapter family under test."""
    if request.param == "openvla":
        return openvla_adapter, vla_observation
    return HFCausalLMAdapter(build_family(request.param), concept_tokenizer), None


def assert_no_hooks(module: nn.Module) -> None:
    """No forward hook of any kind left on ``module`` or any submodule."""
    for name, sub in module.named_modules():
        for attr in (
            "_forward_hooks",
            "_forward_pre_hooks",
            "_forward_hooks_with_kwargs",
            "_forward_pre_hooks_with_kwargs",
            "_forward_hooks_always_called",
        ):
            assert not getattr(sub, attr), f"{name or 'root'}.{attr} still holds hooks"


@pytest.fixture(scope="session")
def no_hooks_left():
    return assert_no_hooks
