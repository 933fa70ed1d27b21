"""Path resolution, action-token codec and normalisation (the shared parts of the protocol)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn
from transformers.pytorch_utils import Conv1D

from interp.adapters import (
    ActionNormStats,
    ActionTokenCodec,
    ModelInputs,
    get_path,
    resolve_path,
    value_vectors_of,
)
from vla_steer.errors import ModelError


class _Inner(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([nn.Linear(2, 2), nn.Linear(2, 2)])
        self.head = nn.Linear(2, 3)
        self.unused = None


class _Outer(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.model = _Inner()


def test_resolve_path_takes_the_first_existing_candidate() -> None:
    root = _Outer()
    path, obj = resolve_path(root, ["model.layers", "model.blocks"])
    assert path == "model.blocks" and obj is root.model.blocks
    assert get_path(root, "model.blocks.1") is root.model.blocks[1]
    assert get_path(root, "model.blocks.7") is None
    assert get_path(root, "model.unused.weight") is None  # a None step counts as missing


def test_layout_error_lists_candidates_and_nearest_children() -> None:
    with pytest.raises(ModelError) as info:
        resolve_path(_Outer(), ["model.layers", "transformer.h"], "decoder layers")
    message = str(info.value)
    assert "'model.layers'" in message and "'transformer.h'" in message
    assert "found at 'model'" in message and "blocks, head" in message


def test_value_vectors_hide_linear_vs_conv1d() -> None:
    linear, conv = nn.Linear(6, 4), Conv1D(4, 6)  # both map d_ffn=6 -> d_model=4
    x = torch.zeros(1, 6)
    x[0, 2] = 1.0  # one active neuron: the output minus the bias is that neuron's value vector
    for module in (linear, conv):
        vectors = value_vectors_of(module)
        assert vectors.shape == (6, 4)
        torch.testing.assert_close(module(x)[0] - module.bias, vectors[2])
    with pytest.raises(ModelError, match="Conv2d"):
        value_vectors_of(nn.Conv2d(1, 1, 1))


def test_action_codec_matches_openvla_bins() -> None:
    codec = ActionTokenCodec()
    assert (codec.token_ids.start, codec.token_ids.stop) == (31744, 32000)
    step = 2.0 / 255.0
    # token 31999 is digit 1 -> first bin centre; 31744 is digit 256 -> clipped to the last centre
    assert codec.decode(31999) == pytest.approx(-1.0 + step / 2)
    assert codec.decode(31744) == pytest.approx(1.0 - step / 2)
    assert list(codec.encode(np.array([-1.0, 1.0, 5.0]))) == [31999, 31744, 31744]
    values = np.linspace(-0.99, 0.99, 41)
    assert np.max(np.abs(codec.decode(codec.encode(values)) - values)) <= step / 2 + 1e-9


def test_norm_stats_round_trip_and_mask() -> None:
    stats = ActionNormStats.from_mapping({"q01": [-0.5, 0.0, 1.0], "q99": [0.5, 2.0, 3.0], "mask": [True, True, False]})
    normalized = np.array([-1.0, 0.5, 0.25])
    raw = stats.unnormalize(normalized)
    assert raw == pytest.approx([-0.5, 1.5, 0.25])  # last dim is unmasked: kept as is
    assert stats.normalize(raw) == pytest.approx(normalized)
    with pytest.raises(ModelError, match="q99"):
        ActionNormStats.from_mapping({"q01": [0.0]})


def test_model_inputs_mask_names_what_exists() -> None:
    inputs = ModelInputs(
        torch.zeros(1, 3, 4),
        torch.ones(1, 3, dtype=torch.long),
        torch.zeros(1, 3, dtype=torch.long),
        {"instruction": torch.tensor([False, True, True])},
    )
    assert inputs.positions("instruction").tolist() == [1, 2]
    with pytest.raises(ModelError, match="instruction"):
        inputs.mask("image")
