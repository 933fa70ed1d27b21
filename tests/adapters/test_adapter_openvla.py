"""OpenVLAAdapter on a small module assembled in OpenVLA's attribute layout."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from interp.adapters import OpenVLAAdapter
from vla_steer.errors import ModelError

ACTION_IDS = range(31744, 32000)
Q01 = np.array([-0.5, -0.4, -0.3, -0.2, -0.1, 0.0, -1.0])
Q99 = np.array([0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.0])
MASK = np.array([True] * 6 + [False])  # the gripper stays as decoded, as in OpenVLA's stats
N_PATCHES = 16  # a 32x32 image through the stand-in backbone's 8x8-stride conv (conftest)


@pytest.fixture(scope="module")
def vla_tokenizer(make_tokenizer):
    return make_tokenizer(32000)


@pytest.fixture(scope="module")
def vla(make_openvla) -> torch.nn.Module:
    return make_openvla()


@pytest.fixture(scope="module")
def adapter(vla, vla_tokenizer) -> OpenVLAAdapter:
    return OpenVLAAdapter(vla, vla_tokenizer, {"q01": Q01.tolist(), "q99": Q99.tolist(), "mask": MASK.tolist()})


@pytest.fixture(scope="module")
def observation() -> dict[str, np.ndarray]:
    return {"image": np.random.default_rng(0).integers(0, 256, size=(32, 32, 3), dtype=np.uint8)}


def _reference_action(vla: nn.Module, tokenizer, observation, instruction: str) -> tuple[list[int], np.ndarray]:
    """Greedy decoding without a KV cache over the full sequence, then OpenVLA's decode formula."""
    lm = vla.language_model
    ids = tokenizer(f"In: What action should the robot take to {instruction.lower()}?\nOut:")["input_ids"]
    pixels = torch.from_numpy(observation["image"]).permute(2, 0, 1).float().unsqueeze(0) / 255.0
    embed = lm.model.embed_tokens
    with torch.no_grad():
        seq = torch.cat(
            [
                embed(torch.tensor([ids[:1]])),
                vla.projector(vla.vision_backbone(pixels)),
                embed(torch.tensor([ids[1:]])),
            ],
            dim=1,
        )
        tokens = []
        for _ in range(7):
            token = int(lm(inputs_embeds=seq).logits[0, -1].argmax())
            tokens.append(token)
            seq = torch.cat([seq, embed(torch.tensor([[token]]))], dim=1)
    bins = np.linspace(-1, 1, 256)
    centers = (bins[:-1] + bins[1:]) / 2
    normalized = centers[np.clip(32000 - np.array(tokens) - 1, 0, 254)]
    action = np.where(MASK, 0.5 * (normalized + 1) * (Q99 - Q01) + Q01, normalized)
    return tokens, action


def test_act_equals_independent_decode(adapter, vla, vla_tokenizer, observation) -> None:
    tokens, expected = _reference_action(vla, vla_tokenizer, observation, "Open the drawer")
    assert all(t in ACTION_IDS for t in tokens)
    action = adapter.act(observation, "Open the drawer")
    assert action.shape == (7,)
    np.testing.assert_allclose(action, expected, rtol=0, atol=1e-12)
    assert np.all(action[MASK] >= Q01[MASK]) and np.all(action[MASK] <= Q99[MASK])
    assert -1.0 <= action[6] <= 1.0


def test_positions_put_the_image_right_after_bos(adapter, vla, vla_tokenizer, observation) -> None:
    inputs = adapter.build_inputs("open the drawer", observation)
    n_text = len(vla_tokenizer("In: What action should the robot take to open the drawer?\nOut:")["input_ids"])
    assert inputs.seq_len == n_text + N_PATCHES
    assert inputs.positions("image").tolist() == list(range(1, 1 + N_PATCHES))
    assert inputs.positions("instruction").tolist() == list(range(1 + N_PATCHES, inputs.seq_len))
    assert set(inputs.masks) == {"image", "instruction"}
    pixels = torch.from_numpy(observation["image"]).permute(2, 0, 1).float().unsqueeze(0) / 255.0
    with torch.no_grad():
        torch.testing.assert_close(
            inputs.inputs_embeds[:, 1 : 1 + N_PATCHES], vla.projector(vla.vision_backbone(pixels))
        )
        logits = adapter.forward(inputs)
        expected = vla.language_model(inputs_embeds=inputs.inputs_embeds).logits
    torch.testing.assert_close(logits, expected, atol=1e-5, rtol=1e-4)


def test_teacher_forced_action_positions(adapter, observation) -> None:
    raw = np.array([0.1, -0.2, 0.3, 0.0, 0.5, 0.7, 1.0])
    inputs = adapter.build_inputs("open the drawer", observation, action=raw)
    action_ids = inputs.input_ids[0, inputs.positions("action")]
    assert inputs.positions("action").tolist() == list(range(inputs.seq_len - 7, inputs.seq_len))
    decoded = adapter.decode_actions(action_ids.numpy())
    bin_width = 2.0 / 255.0 * (Q99 - Q01) / 2.0  # one normalised bin, in raw units
    assert np.all(np.abs(decoded - raw)[MASK] <= bin_width[MASK] / 2 + 1e-9)


def test_structure_and_action_tokens(adapter, vla, vla_tokenizer) -> None:
    assert (adapter.n_layers, adapter.d_model, adapter.d_ffn, adapter.vocab_size) == (2, 32, 64, 32064)
    assert adapter.down_proj(1) is vla.get_submodule("language_model.model.layers.1.mlp.down_proj")
    torch.testing.assert_close(
        adapter.value_vector_matrix(0), vla.language_model.model.layers[0].mlp.down_proj.weight.detach().T
    )
    assert adapter.unembedding().data_ptr() == vla.language_model.lm_head.weight.data_ptr()
    assert adapter.action_token_ids() == list(ACTION_IDS)
    center_12 = -1.0 + (12 + 0.5) * 2.0 / 255.0
    assert adapter.describe_token(32000 - 13) == f"<act bin 12 = {center_12:+.3f}>"
    assert adapter.describe_token(vla_tokenizer.convert_tokens_to_ids("What")) == "What"


def test_empty_token_option_and_norm_stats_from_config(vla, vla_tokenizer) -> None:
    plain = OpenVLAAdapter(vla, vla_tokenizer)
    assert plain.append_empty_token is False  # a WordLevel tokenizer is not Llama's
    with_empty = OpenVLAAdapter(vla, vla_tokenizer, append_empty_token=True)
    assert with_empty.prompt_ids("open the drawer")[-1] == 29871
    assert with_empty.prompt_ids("open the drawer")[:-1] == plain.prompt_ids("open the drawer")
    with pytest.raises(ModelError, match="norm stats"):
        plain.act({"image": np.zeros((32, 32, 3), np.uint8)}, "open the drawer")
    vla.config = type("Config", (), {"norm_stats": {"libero": {"action": {"q01": Q01, "q99": Q99}}}})()
    try:
        from_config = OpenVLAAdapter(vla, vla_tokenizer)
        assert from_config.norm_stats.mask.all() and np.array_equal(from_config.norm_stats.q99, Q99)
    finally:
        del vla.config


def test_bad_layouts_and_observations(make_llama, adapter, vla_tokenizer) -> None:
    with pytest.raises(ModelError) as info:
        OpenVLAAdapter(make_llama(64), vla_tokenizer)
    assert "'language_model.model.layers'" in str(info.value) and "lm_head" in str(info.value)
    with pytest.raises(ModelError, match="pixel_values"):
        adapter.act({"wrist": np.zeros((32, 32, 3), np.uint8)}, "open the drawer")
