"""interp.hf_compat: the KV cache goes by the installed forward's name, and no keyword is swallowed.

The fake modules stand for the two spellings transformers has used (5.27's ``cache``, 5.5 / 5.23's
``past_key_values``), so both are exercised whichever release is installed; the Llama tests run
against the installed one (run them again with another release on PYTHONPATH to check it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import pytest
import torch
from torch import nn

from interp import hf_compat
from interp.hf_compat import (
    cache_argument,
    cache_length,
    call_forward,
    crop_cache,
    forward_kwargs,
    output_cache,
    passed_cache,
)
from vla_steer.errors import ModelError


class NewDecoder(nn.Module):  # 5.27's spelling
    def forward(self, inputs_embeds=None, attention_mask=None, cache=None, use_cache=None, **kwargs: Any):
        return {"cache": cache, "kwargs": kwargs}


class OldDecoder(nn.Module):  # 5.5 / 5.23's spelling
    def forward(self, inputs_embeds=None, attention_mask=None, past_key_values=None, use_cache=None, **kwargs: Any):
        return {"past_key_values": past_key_values, "kwargs": kwargs}


class NoCache(nn.Module):
    def forward(self, pixel_values=None, **kwargs: Any):
        return kwargs


@pytest.mark.parametrize("module,name", [(NewDecoder(), "cache"), (OldDecoder(), "past_key_values")])
@pytest.mark.parametrize("given", ["cache", "past_key_values"])
def test_the_cache_reaches_the_forward_under_its_installed_name(module, name, given):
    marker = object()
    assert cache_argument(module) == name
    out = call_forward(module, inputs_embeds=torch.zeros(1, 2, 4), use_cache=True, **{given: marker})
    assert out[name] is marker and out["kwargs"] == {}  # not one keyword went to **kwargs
    assert passed_cache(module, {name: marker}) is marker


@pytest.mark.parametrize("module", [NewDecoder(), OldDecoder(), NoCache()])
def test_a_keyword_the_signature_does_not_name_raises_model_error_naming_it(module):
    with pytest.raises(ModelError) as err:
        forward_kwargs(module, **{next(iter(hf_compat.forward_parameters(module))): None}, output_hiden_states=True)
    message = str(err.value)
    assert "'output_hiden_states'" in message and type(module).__name__ in message
    assert f"transformers {hf_compat.transformers_version()}" in message


def test_cache_twice_or_to_a_forward_without_one():
    with pytest.raises(ModelError, match="twice"):
        forward_kwargs(NewDecoder(), cache=1, past_key_values=1)
    with pytest.raises(ModelError, match="NoCache.*takes no KV cache"):
        forward_kwargs(NoCache(), pixel_values=1, cache=object())
    assert forward_kwargs(NoCache(), pixel_values=1, cache=None) == {"pixel_values": 1}  # nothing to lose


def test_output_cache_reads_either_field_and_refuses_an_output_without_one():
    @dataclass
    class New:
        cache: Any = None

    @dataclass
    class Old:
        past_key_values: Any = None

    @dataclass
    class Neither:
        last_hidden_state: Any = None

    assert output_cache(New(cache=1)) == 1 and output_cache(Old(past_key_values=2)) == 2
    with pytest.raises(ModelError, match="Neither.*carries no KV cache"):
        output_cache(Neither())


# ---- the installed transformers' Llama -------------------------------------------------------
@pytest.fixture(scope="module")
def llama():
    from transformers import LlamaConfig, LlamaForCausalLM

    torch.manual_seed(0)
    return LlamaForCausalLM(
        LlamaConfig(
            vocab_size=64,
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=2,
            num_key_value_heads=1,
        )
    ).eval()


def test_installed_llama_decodes_from_the_cache_it_returned(llama):
    """Prefill without a cache, then one step from the cache the prefill returned (a Cache in 5.x,
    4.40's legacy tuple of (key, value) pairs): the step's last hidden state equals a full forward's."""
    decoder = llama.model
    assert cache_argument(decoder) in hf_compat.CACHE_NAMES
    with torch.no_grad():
        out = call_forward(decoder, input_ids=torch.tensor([[1, 5, 9]]), cache=None, use_cache=True)
        assert cache_length(output_cache(out)) == 3
        step = call_forward(decoder, input_ids=torch.tensor([[7]]), cache=output_cache(out), use_cache=True)
        full = call_forward(decoder, input_ids=torch.tensor([[1, 5, 9, 7]]), use_cache=False)
    assert cache_length(output_cache(step)) == 4
    torch.testing.assert_close(step.last_hidden_state[:, -1], full.last_hidden_state[:, -1], atol=1e-5, rtol=1e-5)
    without_context = call_forward(decoder, input_ids=torch.tensor([[7]]), use_cache=False).last_hidden_state
    assert not torch.allclose(without_context[:, -1], full.last_hidden_state[:, -1], atol=1e-3)  # context mattered


def test_a_cropped_cache_continues_as_the_shorter_prefix_does_and_the_original_is_untouched(llama):
    """crop_cache on the installed release's cache: a 5-token cache cut to 3, then token 7, gives
    the hidden state of a full forward over the first 3 tokens and 7; the 5-token cache still holds 5."""
    decoder = llama.model
    with torch.no_grad():
        long = output_cache(
            call_forward(decoder, input_ids=torch.tensor([[1, 5, 9, 4, 2]]), cache=None, use_cache=True)
        )
        cropped = crop_cache(long, 3)
        assert cache_length(cropped) == 3 and cache_length(long) == 5
        step = call_forward(
            decoder, input_ids=torch.tensor([[7]]), position_ids=torch.tensor([[3]]), cache=cropped, use_cache=True
        )
        full = call_forward(decoder, input_ids=torch.tensor([[1, 5, 9, 7]]), use_cache=False)
    torch.testing.assert_close(step.last_hidden_state[:, -1], full.last_hidden_state[:, -1], atol=1e-5, rtol=1e-5)
    assert cache_length(long) == 5


def test_cache_length_reads_a_cache_object_and_legacy_tuples():
    key = torch.zeros(1, 2, 5, 4)
    assert cache_length(((key, key), (key, key))) == 5 and cache_length(()) == 0 and cache_length(None) == 0

    class Counted:
        def get_seq_length(self) -> int:
            return 7

    assert cache_length(Counted()) == 7
    with pytest.raises(ModelError, match="KV cache of type str"):
        cache_length("not a cache")


def test_installed_llama_refuses_a_misspelt_keyword(llama):
    with pytest.raises(ModelError, match="LlamaModel.forward .*'position_id'"):
        call_forward(llama.model, input_ids=torch.tensor([[1, 2]]), position_id=torch.tensor([[0, 1]]))


def test_a_gemma_decoder_reads_mixed_embeddings_as_given_under_the_installed_release():
    """4.x's Gemma scales ``inputs_embeds`` by sqrt(hidden_size) in its forward, 5.x in its embedding
    module: through token_embeds and decoder_input_embeds, token ids give the decoder's own output
    for those ids, and embeddings made otherwise (the tiny pi0.5's image tokens) reach layer 0 as given."""
    from transformers import GemmaConfig, GemmaModel

    from interp.hf_compat import decoder_input_embeds, token_embeds

    torch.manual_seed(0)
    config = GemmaConfig(
        vocab_size=32,
        hidden_size=16,
        intermediate_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        num_key_value_heads=1,
        head_dim=8,
        hidden_activation="gelu_pytorch_tanh",
        pad_token_id=0,
    )
    decoder = GemmaModel(config).eval()
    ids = torch.tensor([[3, 7, 1, 9]])
    with torch.no_grad():
        own = call_forward(decoder, input_ids=ids).last_hidden_state
        mixed = call_forward(
            decoder, inputs_embeds=decoder_input_embeds(decoder, token_embeds(decoder, ids))
        ).last_hidden_state
        torch.testing.assert_close(mixed, own, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(token_embeds(decoder, ids), decoder.embed_tokens.weight[ids] * 4.0)  # sqrt(16)
        seen = []

        def first_layer_input(module, args, kwargs):
            seen.append(args[0] if args else kwargs["hidden_states"])

        handle = decoder.layers[0].register_forward_pre_hook(first_layer_input, with_kwargs=True)
        image = torch.randn(1, 4, 16)
        call_forward(decoder, inputs_embeds=decoder_input_embeds(decoder, image))
        handle.remove()
        torch.testing.assert_close(seen[0], image, rtol=1e-6, atol=1e-6)
