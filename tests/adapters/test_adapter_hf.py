"""HFCausalLMAdapter on tiny Llama, Gemma, Qwen2 and GPT-2 models of the real classes."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from transformers import (
    GemmaConfig,
    GemmaForCausalLM,
    GPT2Config,
    GPT2LMHeadModel,
    LlamaConfig,
    LlamaForCausalLM,
    Qwen2Config,
    Qwen2ForCausalLM,
)

from interp.adapters import HFCausalLMAdapter
from vla_steer.errors import ModelError

VOCAB = 128
SIZES = dict(
    vocab_size=VOCAB,
    hidden_size=32,
    intermediate_size=64,
    num_hidden_layers=2,
    num_attention_heads=2,
    num_key_value_heads=1,
    bos_token_id=1,
    eos_token_id=2,
    pad_token_id=0,
)


def _build(family: str) -> nn.Module:
    torch.manual_seed(1)
    if family == "llama":
        return LlamaForCausalLM(LlamaConfig(**SIZES)).eval()
    if family == "gemma":
        return GemmaForCausalLM(GemmaConfig(head_dim=16, **SIZES)).eval()
    if family == "qwen2":
        return Qwen2ForCausalLM(Qwen2Config(**SIZES)).eval()
    config = GPT2Config(
        vocab_size=VOCAB, n_embd=32, n_layer=2, n_head=2, n_inner=64, n_positions=64, bos_token_id=1, eos_token_id=2
    )
    return GPT2LMHeadModel(config).eval()


# family -> (block path, FFN output attribute, final norm path, embedding path)
PUBLISHED = {
    "llama": ("model.layers", "mlp.down_proj", "model.norm", "model.embed_tokens"),
    "gemma": ("model.layers", "mlp.down_proj", "model.norm", "model.embed_tokens"),
    "qwen2": ("model.layers", "mlp.down_proj", "model.norm", "model.embed_tokens"),
    "gpt2": ("transformer.h", "mlp.c_proj", "transformer.ln_f", "transformer.wte"),
}


@pytest.fixture(scope="module", params=sorted(PUBLISHED))
def family_adapter(request: pytest.FixtureRequest, small_tokenizer) -> tuple[str, HFCausalLMAdapter]:
    return request.param, HFCausalLMAdapter(_build(request.param), small_tokenizer)


def test_structure_follows_published_paths(family_adapter) -> None:
    family, adapter = family_adapter
    blocks, ffn_out, norm, embed = PUBLISHED[family]
    module = adapter.module
    assert (adapter.n_layers, adapter.d_model, adapter.d_ffn) == (2, 32, 64)
    assert list(adapter.layer_groups) == ["language"]
    for layer in range(2):
        assert adapter.block(layer) is module.get_submodule(f"{blocks}.{layer}")
        assert adapter.down_proj(layer) is module.get_submodule(f"{blocks}.{layer}.{ffn_out}")
    assert adapter.final_norm() is module.get_submodule(norm)
    assert adapter.module_paths()["language.down_proj"] == f"{blocks}.{{i}}.{ffn_out}"
    assert adapter.input_embedding().data_ptr() == module.get_submodule(embed).weight.data_ptr()
    with pytest.raises(ModelError, match="out of range"):
        adapter.block(2)


def test_value_vectors_are_rows_of_down_proj_weight_transposed(family_adapter) -> None:
    family, adapter = family_adapter
    blocks, ffn_out, _, _ = PUBLISHED[family]
    weight = adapter.module.get_submodule(f"{blocks}.1.{ffn_out}").weight
    expected = weight if family == "gpt2" else weight.T  # Conv1D stores [d_ffn, d_model] already
    vectors = adapter.value_vector_matrix(1)
    assert vectors.shape == (64, 32)
    torch.testing.assert_close(vectors, expected.detach())


def test_unembedding_and_tied_embeddings(family_adapter) -> None:
    family, adapter = family_adapter
    module = adapter.module
    torch.testing.assert_close(adapter.unembedding(), module.lm_head.weight.detach())
    if family in ("gemma", "gpt2"):  # tied by default in these families
        assert adapter.unembedding().data_ptr() == adapter.input_embedding().data_ptr()
    assert adapter.vocab_size == VOCAB


def test_forward_matches_the_model_on_input_ids(family_adapter, small_tokenizer) -> None:
    _, adapter = family_adapter
    inputs = adapter.build_inputs("open the drawer quickly")
    ids = small_tokenizer("open the drawer quickly")["input_ids"]
    assert inputs.input_ids[0].tolist() == ids
    assert inputs.mask("instruction").tolist() == [True] * len(ids)
    with torch.no_grad():
        expected = adapter.module(input_ids=torch.tensor([ids])).logits
        got = adapter.forward(inputs)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-4)


def test_greedy_decode_matches_generate(family_adapter, small_tokenizer) -> None:
    _, adapter = family_adapter
    ids = torch.tensor([small_tokenizer("pick up the bowl")["input_ids"]])
    with torch.no_grad():
        generated = adapter.module.generate(
            ids,
            attention_mask=torch.ones_like(ids),
            max_new_tokens=4,
            min_new_tokens=4,
            do_sample=False,
            pad_token_id=0,
        )
    assert adapter.greedy_decode(adapter.build_inputs("pick up the bowl"), 4) == generated[0, ids.shape[1] :].tolist()


def test_text_only_model_cannot_act(family_adapter, small_tokenizer) -> None:
    _, adapter = family_adapter
    with pytest.raises(ModelError, match="text-only"):
        adapter.act({}, "open the drawer")
    assert adapter.action_token_ids() == []
    word_id = small_tokenizer.convert_tokens_to_ids("drawer")
    assert adapter.describe_token(word_id) == "drawer"
    with pytest.raises(ModelError, match="no 'image' positions"):
        adapter.build_inputs("open").mask("image")


def test_wrong_layout_names_what_was_looked_for(make_llama) -> None:
    with pytest.raises(ModelError) as info:
        HFCausalLMAdapter(nn.Sequential(nn.Linear(2, 2)))
    assert "'model.layers'" in str(info.value) and "'transformer.h'" in str(info.value)
    assert "Sequential" in str(info.value)
    with pytest.raises(ModelError, match="tokenizer"):
        HFCausalLMAdapter(make_llama(VOCAB)).build_inputs("open")
