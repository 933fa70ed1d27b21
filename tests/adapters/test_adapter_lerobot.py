"""PI05Adapter and SmolVLAAdapter on small modules assembled in lerobot's attribute layouts."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from packaging.version import Version
from torch import nn

from interp.hf_compat import transformers_version

#: The stand-ins are built from PaliGemma (transformers 4.41) and SmolVLM (4.50) classes.
NEEDS_TRANSFORMERS = "4.50"
if Version(transformers_version()) < Version(NEEDS_TRANSFORMERS):
    pytest.skip(
        f"lerobot adapter tests need transformers >= {NEEDS_TRANSFORMERS} (PaliGemmaConfig, SmolVLMConfig); "
        f"this is transformers {transformers_version()}",
        allow_module_level=True,
    )

from transformers import (  # noqa: E402  (after the version check)
    AutoModel,
    GemmaConfig,
    GemmaForCausalLM,
    PaliGemmaConfig,
    PaliGemmaForConditionalGeneration,
    SmolVLMConfig,
    SmolVLMForConditionalGeneration,
)

from interp.adapters import PI05Adapter, SmolVLAAdapter  # noqa: E402
from vla_steer.errors import ModelError  # noqa: E402

VOCAB = 400
DIGITS = tuple(str(i) for i in range(256))
TEXT = dict(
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
VISION = dict(
    hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, image_size=32, patch_size=8
)
STATE = np.array([-1.0, -0.5, 0.0, 0.3, 0.999, 1.0, -0.01, 0.5])


def _holder(**children: nn.Module) -> nn.Module:
    module = nn.Module()
    for name, child in children.items():
        setattr(module, name, child)
    return module


class PolicyLike(nn.Module):
    """A lerobot-style policy root (``policy.model...``) whose select_action runs the action
    expert on the state, so act() has something real to delegate to."""

    def __init__(self, model: nn.Module, expert_path: str, d_expert: int) -> None:
        super().__init__()
        self.model = model
        self.expert_path = expert_path
        self.state_in = nn.Linear(len(STATE), d_expert)
        self.action_out = nn.Linear(d_expert, 7)

    def select_action(self, batch: dict) -> torch.Tensor:
        assert batch["task"] == ["open the drawer"]
        state = torch.as_tensor(batch["state"], dtype=torch.float32).reshape(1, 1, -1)
        hidden = self.get_submodule(self.expert_path)(inputs_embeds=self.state_in(state)).last_hidden_state
        return self.action_out(hidden[:, 0])


def _pi05_root(with_policy: bool) -> nn.Module:
    torch.manual_seed(0)
    paligemma = PaliGemmaForConditionalGeneration(
        PaliGemmaConfig(
            text_config={**TEXT, "head_dim": 16}, vision_config=VISION, projection_dim=32, image_token_index=VOCAB - 1
        )
    )
    expert = GemmaForCausalLM(GemmaConfig(**{**TEXT, "hidden_size": 16, "intermediate_size": 48, "head_dim": 16}))
    expert.model.embed_tokens = None  # lerobot drops the action expert's token embedding
    model = _holder(paligemma_with_expert=_holder(paligemma=paligemma, gemma_expert=expert))
    path = "model.paligemma_with_expert.gemma_expert.model"
    return (PolicyLike(model, path, 16) if with_policy else _holder(model=model)).eval()


def _smolvla_root() -> nn.Module:
    torch.manual_seed(0)
    vlm = SmolVLMForConditionalGeneration(
        SmolVLMConfig(
            text_config={**TEXT, "model_type": "llama"}, vision_config=VISION, scale_factor=2, image_token_id=VOCAB - 1
        )
    )
    expert_config = copy.deepcopy(vlm.config.text_config)
    expert_config.hidden_size, expert_config.intermediate_size, expert_config.head_dim = 24, 48, 12
    lm_expert = AutoModel.from_config(expert_config)  # as lerobot builds it: a LlamaModel
    lm_expert.embed_tokens = None
    model = _holder(vlm_with_expert=_holder(vlm=vlm, lm_expert=lm_expert), state_proj=nn.Linear(32, 32))
    return PolicyLike(model, "model.vlm_with_expert.lm_expert", 24).eval()


@pytest.fixture(scope="module")
def tokenizer(make_tokenizer):
    return make_tokenizer(VOCAB, DIGITS)


@pytest.fixture(scope="module")
def pi05(tokenizer) -> PI05Adapter:
    return PI05Adapter(_pi05_root(with_policy=True), tokenizer)


@pytest.fixture(scope="module")
def smolvla(tokenizer) -> SmolVLAAdapter:
    return SmolVLAAdapter(_smolvla_root(), tokenizer)


@pytest.fixture(scope="module")
def observation() -> dict:
    return {"pixel_values": torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0)), "state": STATE}


PI05_PATHS = {
    "knowledge": "model.paligemma_with_expert.paligemma.model.language_model.layers",
    "action": "model.paligemma_with_expert.gemma_expert.model.layers",
}
SMOLVLA_PATHS = {
    "vlm": "model.vlm_with_expert.vlm.model.text_model.layers",
    "expert": "model.vlm_with_expert.lm_expert.layers",
}


@pytest.mark.parametrize(
    "which, paths, widths",
    [
        ("pi05", PI05_PATHS, {"knowledge": 32, "action": 16}),
        ("smolvla", SMOLVLA_PATHS, {"vlm": 32, "expert": 24}),
    ],
)
def test_both_experts_are_layer_groups(request, which, paths, widths) -> None:
    adapter = request.getfixturevalue(which)
    root = adapter.module
    assert list(adapter.layer_groups) == list(paths)
    assert adapter.default_group == next(iter(paths))
    for group, layers_path in paths.items():
        spec = adapter.layer_groups[group]
        assert (spec.n_layers, spec.d_model) == (2, widths[group])
        assert adapter.module_paths()[f"{group}.down_proj"] == f"{layers_path}.{{i}}.mlp.down_proj"
        for layer in range(2):
            published = root.get_submodule(f"{layers_path}.{layer}.mlp.down_proj")
            assert adapter.down_proj(layer, group) is published
            assert adapter.block(layer, group) is root.get_submodule(f"{layers_path}.{layer}")
            torch.testing.assert_close(adapter.value_vector_matrix(layer, group), published.weight.detach().T)
    assert adapter.final_norm() is root.get_submodule(paths[adapter.default_group].removesuffix(".layers") + ".norm")
    with pytest.raises(ModelError, match="no layer group 'language'"):
        adapter.block(0, "language")


def test_pi05_unembedding_is_tied_to_the_embedding(pi05) -> None:
    paligemma = pi05.module.get_submodule("model.paligemma_with_expert.paligemma")
    assert pi05.unembedding().data_ptr() == paligemma.lm_head.weight.data_ptr()
    assert pi05.unembedding().data_ptr() == paligemma.model.language_model.embed_tokens.weight.data_ptr()
    assert pi05.vocab_size == VOCAB


def test_pi05_prefix_positions(pi05, tokenizer, observation) -> None:
    inputs = pi05.build_inputs("open_the drawer", observation)
    head = tokenizer("Task: open the drawer, State: ")["input_ids"]
    tail = tokenizer(";\nAction: ", add_special_tokens=False)["input_ids"]
    n_image = 2 * 16  # two cameras, (32 / 8) ** 2 patches each
    assert inputs.seq_len == n_image + len(head) + len(STATE) + len(tail)
    assert inputs.positions("image").tolist() == list(range(n_image))
    state_pos = inputs.positions("state")
    assert state_pos.tolist() == list(range(n_image + len(head), n_image + len(head) + len(STATE)))
    # pi0.5 writes the state as bin numbers: floor((s + 1) / 2 * 256), top edge in the last bin
    expected_bins = np.minimum(np.floor((STATE + 1) / 2 * 256), 255).astype(int)
    assert tokenizer.convert_ids_to_tokens(inputs.input_ids[0, state_pos].tolist()) == [str(b) for b in expected_bins]
    assert inputs.mask("instruction").sum() == len(head) + len(tail)
    vision = pi05.module.get_submodule("model.paligemma_with_expert.paligemma.model")
    with torch.no_grad():
        camera_1 = vision.multi_modal_projector(vision.vision_tower(observation["pixel_values"][1:]).last_hidden_state)
    torch.testing.assert_close(inputs.inputs_embeds[:, 16:32], camera_1)


def test_pi05_forward_through_the_knowledge_expert(pi05, observation) -> None:
    inputs = pi05.build_inputs("open the drawer", observation)
    captured = []
    handle = pi05.block(1, "knowledge").register_forward_hook(lambda m, i, o: captured.append(o))
    try:
        with torch.no_grad():
            logits = pi05.forward(inputs)
    finally:
        handle.remove()
    paligemma = pi05.module.get_submodule("model.paligemma_with_expert.paligemma")
    with torch.no_grad():
        hidden = paligemma.model.language_model(inputs_embeds=inputs.inputs_embeds).last_hidden_state
    torch.testing.assert_close(logits, paligemma.lm_head(hidden))
    residual = captured[0][0] if isinstance(captured[0], tuple) else captured[0]
    assert logits.shape == (1, inputs.seq_len, VOCAB) and residual.shape == (1, inputs.seq_len, 32)


def test_smolvla_prefix_images_language_state(smolvla, tokenizer, observation) -> None:
    inputs = smolvla.build_inputs("open the drawer", observation)
    n_text = len(tokenizer("open the drawer\n")["input_ids"])
    n_image = 2 * 4  # 16 patches per camera, pixel-shuffled by scale factor 2 -> 4 tokens
    assert inputs.seq_len == n_image + n_text + 1
    assert inputs.positions("image").tolist() == list(range(n_image))
    assert inputs.positions("instruction").tolist() == list(range(n_image, n_image + n_text))
    assert inputs.positions("state").tolist() == [inputs.seq_len - 1]
    proj = smolvla.module.get_submodule("model.state_proj")
    padded = torch.cat([torch.tensor(STATE, dtype=torch.float32), torch.zeros(32 - len(STATE))])
    with torch.no_grad():
        torch.testing.assert_close(inputs.inputs_embeds[0, -1], proj(padded))
        logits = smolvla.forward(inputs)
    assert logits.shape == (1, inputs.seq_len, VOCAB)


def test_act_delegates_to_select_action(pi05, smolvla, observation) -> None:
    for adapter in (pi05, smolvla):
        expert = adapter.block(0, list(adapter.layer_groups)[1])
        calls = []
        handle = expert.register_forward_hook(lambda m, i, o: calls.append(1))
        try:
            action = adapter.act(observation, "open the drawer")
        finally:
            handle.remove()
        with torch.no_grad():
            expected = adapter.module.select_action({**observation, "task": ["open the drawer"]})
        assert action.shape == (7,) and calls  # the action expert ran inside select_action
        np.testing.assert_allclose(action, expected[0].numpy(), rtol=0, atol=1e-6)


def test_act_with_processors(tokenizer, observation) -> None:
    root = _pi05_root(with_policy=True)
    adapter = PI05Adapter(
        root,
        tokenizer,
        preprocessor=lambda b: {**b, "state": np.asarray(b["state"]) * 0.5},
        postprocessor=lambda a: a * 2.0,
    )
    with torch.no_grad():
        expected = 2.0 * root.select_action({**observation, "state": STATE * 0.5, "task": ["open the drawer"]})
    np.testing.assert_allclose(adapter.act(observation, "open the drawer"), expected[0].numpy(), atol=1e-6)


def test_without_lerobot_act_says_what_is_needed(tokenizer) -> None:
    adapter = PI05Adapter(_pi05_root(with_policy=False), tokenizer)
    with pytest.raises(ModelError, match=r"lerobot.*Python >= 3.12"):
        adapter.act({"state": STATE}, "open the drawer")


def test_wrong_layout_lists_the_lerobot_paths(tokenizer) -> None:
    with pytest.raises(ModelError) as info:
        SmolVLAAdapter(_pi05_root(with_policy=False), tokenizer)
    message = str(info.value)
    assert "'model.vlm_with_expert.vlm.model.text_model.layers'" in message
    assert "found at 'model'" in message and "paligemma_with_expert" in message
