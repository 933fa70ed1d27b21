"""interp.hooks: captures against recomputation, interventions against hand edits, phase semantics
under KV-cache decoding, and hooks that never outlive their context."""

from __future__ import annotations

import pytest
import torch

from interp.adapters import ModelInputs
from interp.hooks import (
    HookError,
    Site,
    add_vector,
    capture,
    compose,
    hook_sites,
    override_neurons,
    replace_activation,
    sites,
)
from vla_steer.errors import ModelError


def _inputs(adapter, observation, text: str = "open the drawer quickly") -> ModelInputs:
    return adapter.build_inputs(text, observation)


def _mlp_recompute(block: torch.nn.Module, mlp_input: torch.Tensor) -> torch.Tensor:
    """The FFN activation computed from the MLP's input with the block's own weights."""
    mlp = block.mlp
    if hasattr(mlp, "gate_proj"):  # Llama / Gemma: act(gate(x)) * up(x)
        return mlp.act_fn(mlp.gate_proj(mlp_input)) * mlp.up_proj(mlp_input)
    return mlp.act(mlp.c_fc(mlp_input))  # GPT-2


def _down(adapter, layer: int, activation: torch.Tensor) -> torch.Tensor:
    return adapter.down_proj(layer)(activation)


@torch.no_grad()
def test_captures_match_recomputation_from_module_outputs(any_adapter, no_hooks_left) -> None:
    adapter, observation = any_adapter
    inputs = _inputs(adapter, observation)
    mlp_inputs = []  # a plain torch hook, independent of interp.hooks
    raw = adapter.block(1).mlp.register_forward_pre_hook(lambda m, args: mlp_inputs.append(args[0].clone()))
    wanted = [*sites("resid", [0, 1]), *sites("ffn", [0, 1]), Site("attn", 1)]
    try:
        with capture(adapter, wanted, positions="all", phase="prefill") as cap:
            logits = adapter.forward(inputs)
    finally:
        raw.remove()
    resid0, resid1 = cap.stack(Site("resid", 0)), cap.stack(Site("resid", 1))
    ffn1, attn1 = cap.stack(Site("ffn", 1)), cap.stack(Site("attn", 1))
    assert resid0.shape == (inputs.seq_len, adapter.d_model) and ffn1.shape == (inputs.seq_len, adapter.d_ffn)
    # the last residual, through the final norm and the unembedding, gives the model's logits
    expected = adapter.final_norm()(resid1) @ adapter.unembedding().T
    torch.testing.assert_close(expected, logits[0], atol=1e-4, rtol=1e-4)
    # the FFN activation equals the MLP recomputed from its input
    torch.testing.assert_close(ffn1, _mlp_recompute(adapter.block(1), mlp_inputs[0][0]), atol=1e-5, rtol=1e-5)
    # pre-norm block: resid_1 = resid_0 + attention output + down_proj(FFN activation)
    torch.testing.assert_close(resid1, resid0 + attn1 + _down(adapter, 1, ffn1), atol=1e-5, rtol=1e-5)
    no_hooks_left(adapter.module)


@torch.no_grad()
def test_named_positions_select_the_input_masks(openvla_adapter, vla_observation) -> None:
    adapter = openvla_adapter
    inputs = _inputs(adapter, vla_observation)
    site = Site("resid", 0)
    explicit = [0, 2, 5]
    grabbed = {}
    for spec in ("all", "instruction", "image", "last", explicit):
        with capture(adapter, [site], positions=spec) as cap:
            adapter.forward(inputs)
        grabbed[str(spec)] = cap.records[0]
    full = grabbed["all"].value[0]
    for kind in ("instruction", "image"):
        where = inputs.positions(kind)
        assert grabbed[kind].positions.tolist() == where.tolist()
        torch.testing.assert_close(grabbed[kind].value[0], full[where])
    assert grabbed["last"].positions.tolist() == [inputs.seq_len - 1]
    assert grabbed[str(explicit)].positions.tolist() == explicit
    torch.testing.assert_close(grabbed[str(explicit)].value[0], full[explicit])


@torch.no_grad()
def test_override_equals_hand_edit_then_down_proj(any_adapter, no_hooks_left) -> None:
    adapter, observation = any_adapter
    inputs = _inputs(adapter, observation)
    neurons, alpha, layer = [3, 17, 40], 5.0, 1
    with capture(adapter, [Site("ffn", layer)]) as clean:
        clean_logits = adapter.forward(inputs)
    outputs, seen = [], []
    down = adapter.down_proj(layer)
    # registered before the override: sees the model's own tensor, which must stay untouched
    keep_ref = down.register_forward_pre_hook(lambda m, args: seen.append((args[0], args[0].clone())))
    after = down.register_forward_hook(lambda m, args, out: outputs.append(out.clone()))
    try:
        with override_neurons(adapter, {layer: neurons}, alpha):
            steered_logits = adapter.forward(inputs)
    finally:
        keep_ref.remove(), after.remove()
    edited = clean.stack(Site("ffn", layer)).clone()
    edited[:, neurons] = alpha
    torch.testing.assert_close(outputs[0][0], down(edited), atol=1e-5, rtol=1e-5)
    original, snapshot = seen[0]
    assert torch.equal(original, snapshot), "the hook edited a tensor it did not create"
    assert not torch.allclose(steered_logits, clean_logits)
    no_hooks_left(adapter.module)


@torch.no_grad()
def test_add_and_replace_edit_only_the_chosen_positions(llama_adapter) -> None:
    adapter = llama_adapter
    inputs = _inputs(adapter, None)
    vector = torch.randn(adapter.d_model, generator=torch.Generator().manual_seed(0))
    with capture(adapter, [Site("resid", 0)]) as clean:
        adapter.forward(inputs)
    with (
        add_vector(adapter, Site("resid", 0), vector, scale=2.0, positions="last"),
        capture(adapter, [Site("resid", 0)]) as steered,
    ):
        adapter.forward(inputs)
    expected = clean.stack(Site("resid", 0)).clone()
    expected[-1] += 2.0 * vector
    torch.testing.assert_close(steered.stack(Site("resid", 0)), expected)
    outputs = []
    handle = adapter.down_proj(0).register_forward_hook(lambda m, a, out: outputs.append(out.clone()))
    try:
        with replace_activation(adapter, Site("ffn", 0), torch.zeros(adapter.d_ffn), positions=[1, 2]):
            adapter.forward(inputs)
        with replace_activation(adapter, Site("ffn", 0), lambda x, info: x.mul_(0.0), positions=[1, 2]):
            adapter.forward(inputs)  # a function that edits in place gets a copy
    finally:
        handle.remove()
    for out in outputs:  # Llama's down_proj has no bias: a zero activation gives a zero output
        assert torch.count_nonzero(out[0, 1:3]) == 0 and torch.count_nonzero(out[0, [0, 3]]) > 0


@torch.no_grad()
def test_contexts_compose_in_entry_order(llama_adapter, no_hooks_left) -> None:
    adapter = llama_adapter
    inputs = _inputs(adapter, None)
    site = Site("ffn", 0)
    with compose(capture(adapter, [site]), override_neurons(adapter, {0: [5]}, 9.0), capture(adapter, [site])) as (
        before,
        _,
        after,
    ):
        adapter.forward(inputs)
    assert not torch.all(before.stack(site)[:, 5] == 9.0)
    assert torch.all(after.stack(site)[:, 5] == 9.0)
    no_hooks_left(adapter.module)


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_no_hook_survives_an_exception(llama_adapter, no_hooks_left, error) -> None:
    adapter = llama_adapter
    with pytest.raises(error):
        with capture(adapter, sites("resid", [0, 1]), phase="every_step"):
            with (
                override_neurons(adapter, {0: [1], 1: [2]}, 3.0),
                add_vector(adapter, Site("resid", 1), torch.ones(32)),
            ):
                adapter.forward(_inputs(adapter, None))
                raise error("stop")
    no_hooks_left(adapter.module)
    with pytest.raises(ModelError, match="out of range"):  # a bad site fails before anything is registered
        with capture(adapter, [Site("resid", 0), Site("resid", 5)]):
            pass
    no_hooks_left(adapter.module)


# ---- KV-cache phase semantics -----------------------------------------------------------------
def _no_cache_inputs(adapter, prompt: ModelInputs, tokens: list[int]) -> ModelInputs:
    """Prompt + generated tokens as one full forward (what decoding without a cache recomputes)."""
    embeds = torch.cat([prompt.inputs_embeds, adapter.embed_tokens(torch.tensor([tokens], dtype=torch.long))], dim=1)
    return ModelInputs(embeds, torch.ones(embeds.shape[:2], dtype=torch.long), torch.zeros(embeds.shape[:2]), {})


@torch.no_grad()
def _no_cache_decode(adapter, prompt: ModelInputs, n: int) -> list[int]:
    tokens: list[int] = []
    for _ in range(n):
        tokens.append(int(adapter.forward(_no_cache_inputs(adapter, prompt, tokens))[0, -1].argmax()))
    return tokens


@torch.no_grad()
def test_prefill_and_every_step_under_kv_cache(llama_adapter) -> None:
    adapter, n = llama_adapter, 4
    prompt = _inputs(adapter, None)
    length, site = prompt.seq_len, Site("resid", 1)
    with capture(adapter, [site], phase="prefill") as pre, capture(adapter, [site], phase="every_step") as every:
        tokens = adapter.greedy_decode(prompt, n)
    assert [(r.info.phase, r.info.offset, r.info.step) for r in pre.records] == [("prefill", 0, 0)]
    assert [(r.info.phase, r.info.offset, r.info.step) for r in every.records] == (
        [("prefill", 0, 0)] + [("decode", length + k, k + 1) for k in range(n - 1)]
    )
    assert [r.positions.tolist() for r in every.records[1:]] == [[length + k] for k in range(n - 1)]
    assert tokens == _no_cache_decode(adapter, prompt, n)
    with capture(adapter, [site]) as full:  # the same positions, recomputed without a cache
        adapter.forward(_no_cache_inputs(adapter, prompt, tokens[:-1]))
    torch.testing.assert_close(every.stack(site), full.stack(site), atol=1e-5, rtol=1e-5)


@torch.no_grad()
def test_override_phases_match_no_cache_recomputation(llama_adapter) -> None:
    """every_step = override at every position of every pass; prefill = only the prompt's positions."""
    adapter, n, neurons = llama_adapter, 4, {0: [1, 9], 1: [4]}
    prompt = _inputs(adapter, None)
    site = Site("resid", 1)
    calls = {"prefill": 0, "every_step": 0}
    for phase, no_cache_positions in (("every_step", "all"), ("prefill", list(range(prompt.seq_len)))):
        counter = hook_sites(
            adapter, [Site("ffn", 0)], lambda *a, p=phase: calls.__setitem__(p, calls[p] + 1), phase=phase
        )
        with (
            override_neurons(adapter, neurons, 6.0, phase=phase),
            counter,
            capture(adapter, [site], phase="every_step") as cached,
        ):
            tokens = adapter.greedy_decode(prompt, n)
        with override_neurons(adapter, neurons, 6.0, positions=no_cache_positions), capture(adapter, [site]) as full:
            adapter.forward(_no_cache_inputs(adapter, prompt, tokens[:-1]))
        torch.testing.assert_close(cached.stack(site), full.stack(site), atol=1e-5, rtol=1e-5)
    assert calls == {"prefill": 1, "every_step": n}


@torch.no_grad()
def test_decode_positions_are_action_positions(llama_adapter) -> None:
    adapter = llama_adapter
    prompt = _inputs(adapter, None)
    with (
        capture(adapter, [Site("resid", 0)], positions="action", phase="every_step") as actions,
        capture(adapter, [Site("resid", 0)], positions="instruction", phase="every_step") as words,
    ):
        adapter.greedy_decode(prompt, 3)
    assert [r.info.phase for r in actions.records] == ["decode", "decode"]  # the prompt has no action yet
    assert [r.info.phase for r in words.records] == ["prefill"]
    assert words.records[0].positions.tolist() == prompt.positions("instruction").tolist()


def test_bad_specs_name_the_value(llama_adapter) -> None:
    adapter = llama_adapter
    with pytest.raises(HookError, match="instructions"):
        with capture(adapter, [Site("resid", 0)], positions="instructions"):
            pass
    with pytest.raises(HookError, match="decode_only"):
        with capture(adapter, [Site("resid", 0)], phase="decode_only"):
            pass
    with pytest.raises(HookError, match="mlp"):
        Site("mlp", 0)
    with pytest.raises(HookError, match="0..63"):
        with override_neurons(adapter, {0: [64]}, 1.0):
            pass
    odd = ModelInputs(torch.zeros(1, 3, 32), torch.ones(1, 3, dtype=torch.long), torch.zeros(1, 3), {})
    with pytest.raises(ModelError, match="3-position"):
        with capture(adapter, [Site("resid", 0)], positions="instruction"), torch.no_grad():
            adapter.build_inputs("open the drawer")  # masks of another length
            adapter.forward(odd)
