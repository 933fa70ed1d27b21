"""interp.value_vectors: flat indexing, streamed top-k against a full matmul, the action-token
statistic, and the files `vla-steer value-vectors` writes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from interp.value_vectors import (
    TopTokens,
    action_token_fraction,
    all_value_vectors,
    flat_index,
    project_value_vectors,
    read_top_tokens,
    split_flat_index,
    stream_topk,
    write_value_vector_report,
)
from vla_steer.errors import ModelError, VlaSteerError


def test_flat_index_rows_are_down_proj_columns(hf_adapter) -> None:
    adapter = hf_adapter
    vectors = all_value_vectors(adapter)
    assert vectors.shape == (adapter.n_layers * adapter.d_ffn, adapter.d_model)
    for layer, neuron in [(0, 0), (1, 5), (1, adapter.d_ffn - 1)]:
        flat = flat_index(layer, neuron, adapter.d_ffn)
        assert split_flat_index(flat, adapter.d_ffn) == (layer, neuron)
        unit = torch.zeros(adapter.d_ffn)
        unit[neuron] = 1.0  # what the neuron adds per unit activation, bias removed
        down = adapter.down_proj(layer)
        added = down(unit[None]) - down(torch.zeros(1, adapter.d_ffn))
        torch.testing.assert_close(vectors[flat], added[0].detach(), atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("final_norm", [False, True])
def test_streamed_topk_equals_full_matmul(hf_adapter, final_norm) -> None:
    adapter = hf_adapter
    top = project_value_vectors(adapter, top_k=7, final_norm=final_norm, batch_rows=9)
    vectors = all_value_vectors(adapter)
    with torch.no_grad():
        projected = adapter.final_norm()(vectors) if final_norm else vectors
        brute = torch.topk(projected @ adapter.unembedding().T, 7, dim=1)
    np.testing.assert_array_equal(top.token_ids, brute.indices.numpy())
    np.testing.assert_allclose(top.logits, brute.values.numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(top.flat_index, np.arange(len(vectors)))


def test_memory_is_bounded_by_the_batch() -> None:
    chunks = []
    vectors, unembedding = torch.randn(50, 8), torch.randn(300, 8)
    values, ids = stream_topk(vectors, unembedding, 4, batch_rows=16, transform=lambda x: chunks.append(len(x)) or x)
    assert max(chunks) <= 16 and sum(chunks) == 50
    torch.testing.assert_close(values, torch.topk(vectors @ unembedding.T, 4, dim=1).values)


def test_action_fraction_counts_more_than_half() -> None:
    action = list(range(100, 110))
    rows = [
        [100, 101, 102, 103, 104, 1, 2, 3, 4, 5],  # 5 of 10: not dominated
        [100, 101, 102, 103, 104, 105, 2, 3, 4, 5],  # 6 of 10: dominated
        [1, 2, 3, 4, 5, 6, 7, 8, 9, 10],
        [100, 101, 102, 103, 104, 105, 106, 107, 108, 109],
    ]
    top = TopTokens(np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1]), np.array(rows), np.zeros((4, 10), np.float32), 2)
    stats = action_token_fraction(top, action)
    assert [row["fraction"] for row in stats["per_layer"]] == [0.5, 0.5]
    assert stats["overall_fraction"] == 0.5 and "more than 0.5" in stats["definition"]


def test_report_files_read_back(openvla_adapter, tmp_path) -> None:
    adapter = openvla_adapter
    stats = write_value_vector_report(adapter, tmp_path, top_k=10, source="openvla-like")
    # only the action rows of this LM head are non-zero, so every top-10 is action tokens
    assert stats["overall_fraction"] == 1.0 and len(stats["per_layer"]) == 2
    lines = (tmp_path / "top_tokens.jsonl").read_text().splitlines()
    assert len(lines) == adapter.n_layers * adapter.d_ffn
    first = json.loads(lines[70])
    assert set(first) == {"flat_index", "layer", "neuron", "token_ids", "tokens", "logits"}
    assert (first["flat_index"], first["layer"], first["neuron"]) == (70, 1, 6)
    assert first["tokens"] == [adapter.describe_token(i) for i in first["token_ids"]]
    assert all(token.startswith("<act bin ") for token in first["tokens"])  # action bins shown as values
    assert first["logits"] == sorted(first["logits"], reverse=True)
    assert "L1" in (tmp_path / "top_tokens.txt").read_text().splitlines()[71]
    assert (tmp_path / "action_token_fraction.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    saved = json.loads((tmp_path / "action_token_fraction.json").read_text())
    assert saved["per_layer"][1]["fraction"] == 1.0 and saved["model"]["d_ffn"] == 64
    again = read_top_tokens(tmp_path)
    np.testing.assert_array_equal(again.token_ids, project_value_vectors(adapter, top_k=10).token_ids)


def test_bad_layers_and_k(llama_adapter) -> None:
    with pytest.raises(ModelError, match="layer 2 out of range"):
        project_value_vectors(llama_adapter, layers=[2])
    with pytest.raises(VlaSteerError, match="top-k"):
        project_value_vectors(llama_adapter, top_k=0)
