"""interp.token_space: semantic embeddings, knn / kmeans / random selection, layer ranges, YAML
round trips, Häon-style dictionaries and the bad-input errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml
from transformers import LlamaConfig, LlamaForCausalLM

from interp.adapters import HFCausalLMAdapter
from interp.token_space import (
    ClusterFileError,
    ConceptError,
    concept_embedding,
    find_cluster,
    layer_range,
    load_cluster,
    plot_tsne,
    random_like,
    save_cluster,
    semantic_embeddings,
)
from interp.value_vectors import all_value_vectors, project_value_vectors
from vla_steer.errors import ModelError


def test_semantic_embedding_is_the_softmax_weighted_token_mean(llama_adapter) -> None:
    adapter = llama_adapter
    top = project_value_vectors(adapter, top_k=5)
    embeds = semantic_embeddings(top, adapter.input_embedding())
    table = adapter.input_embedding()
    for row in (0, 77):
        weights = np.exp(top.logits[row] - top.logits[row].max())
        weights /= weights.sum()
        expected = sum(w * table[i] for w, i in zip(weights, top.token_ids[row]))
        torch.testing.assert_close(embeds[row], expected.float(), atol=1e-5, rtol=1e-5)
    vocab = adapter.tokenizer.get_vocab()
    torch.testing.assert_close(
        concept_embedding(adapter, "fast,quick"), (table[vocab["fast"]] + table[vocab["quick"]]) / 2
    )


def test_knn_takes_the_most_cosine_similar_neurons(llama_adapter) -> None:
    adapter = llama_adapter
    search = find_cluster(adapter, "fast", method="knn", size=10, layers="full")
    # brute force: cosine of every neuron's semantic embedding with the concept
    top = project_value_vectors(adapter, top_k=5)
    embeds = semantic_embeddings(top, adapter.input_embedding())
    concept = adapter.input_embedding()[adapter.tokenizer.get_vocab()["fast"]]
    cos = (embeds @ concept / (embeds.norm(dim=1) * concept.norm())).numpy()
    expected = np.argsort(-cos)[:10]
    assert search.cluster.flat_indices == expected.tolist()
    np.testing.assert_allclose([n.cosine for n in search.cluster.neurons], cos[expected], atol=1e-5)
    first = search.cluster.neurons[0]
    assert first.tokens == [adapter.describe_token(i) for i in top.token_ids[expected[0]]]


def test_kmeans_picks_the_cluster_nearest_the_concept(llama_adapter) -> None:
    adapter = llama_adapter
    search = find_cluster(adapter, "slow", method="kmeans", size=None, n_clusters=4, seed=0)
    label = search.concept_label
    members = np.flatnonzero(search.labels == label)
    assert sorted(search.cluster.flat_indices) == sorted(search.top.flat_index[members].tolist())
    unit = torch.nn.functional.normalize(search.embeddings, dim=1)
    concept = concept_embedding(adapter, "slow")
    centroid_cos = [float(torch.cosine_similarity(unit[search.labels == k].mean(0), concept, dim=0)) for k in range(4)]
    assert label == int(np.argmax(centroid_cos))
    keep = find_cluster(adapter, "slow", method="kmeans", size=3, n_clusters=4, seed=0).cluster
    assert keep.flat_indices == search.cluster.flat_indices[:3]  # best first within the cluster


def test_selection_is_deterministic_under_a_seed(llama_adapter, tmp_path) -> None:
    adapter = llama_adapter
    for method in ("kmeans", "random"):
        a = find_cluster(adapter, "up", method=method, size=6, n_clusters=4, seed=3).cluster
        b = find_cluster(adapter, "up", method=method, size=6, n_clusters=4, seed=3).cluster
        save_cluster(a, tmp_path / "a.yaml"), save_cluster(b, tmp_path / "b.yaml")
        strip = lambda p: {k: v for k, v in yaml.safe_load(p.read_text()).items() if k != "provenance"}  # noqa: E731
        assert strip(tmp_path / "a.yaml") == strip(tmp_path / "b.yaml")
    other = find_cluster(adapter, "up", method="random", size=6, seed=4).cluster
    assert other.flat_indices != a.flat_indices


def test_random_control_matches_the_per_layer_distribution(llama_adapter) -> None:
    adapter = llama_adapter
    fast = find_cluster(adapter, "fast", method="knn", size=12).cluster
    for control in (random_like(fast, seed=0), find_cluster(adapter, None, method="random", like=fast, seed=0).cluster):
        assert {k: len(v) for k, v in control.by_layer().items()} == {k: len(v) for k, v in fast.by_layer().items()}
        assert not set(control.flat_indices) & set(fast.flat_indices)
    assert random_like(fast, seed=0).flat_indices == random_like(fast, seed=0).flat_indices


def test_layer_ranges() -> None:
    assert layer_range("full", 6) == [0, 1, 2, 3, 4, 5]
    assert layer_range("early", 6) == [0, 1, 2] and layer_range("late", 6) == [3, 4, 5]
    assert layer_range("0-1,4", 6) == [0, 1, 4] and layer_range([5, 2], 6) == [2, 5]
    with pytest.raises(ModelError, match="layer 6 out of range.*0..5"):
        layer_range("2-7", 6)
    with pytest.raises(ModelError, match="cannot read"):
        layer_range("middle", 6)


def test_yaml_round_trip(llama_adapter, tmp_path) -> None:
    cluster = find_cluster(llama_adapter, "fast", method="knn", size=5, layers="late", seed=0).cluster
    path = save_cluster(cluster, tmp_path / "clusters" / "fast.yaml")
    raw = yaml.safe_load(path.read_text())
    assert {"concept", "method", "parameters", "seed", "model", "neurons"} <= set(raw)
    assert set(raw["neurons"][0]) == {"flat_index", "layer", "neuron", "cosine", "tokens"}
    assert all(n["layer"] == 1 for n in raw["neurons"])
    loaded = load_cluster(path, llama_adapter)
    assert loaded == cluster


def test_haon_dictionary_loads(llama_adapter, tmp_path) -> None:
    path = tmp_path / "dictionaries.yaml"
    path.write_text("blank: {}\n\nup_3:\n  70: ['up', 'Up', '[action: -0.227]']\n  5: ['raised']\n  127: high\n")
    cluster = load_cluster(path, llama_adapter)  # the only non-empty dictionary
    assert cluster.concept == "up_3" and cluster.flat_indices == [70, 5, 127]
    assert [(n.layer, n.neuron) for n in cluster.neurons] == [(1, 6), (0, 5), (1, 63)]
    assert cluster.neurons[0].tokens == ["up", "Up", "[action: -0.227]"] and cluster.neurons[2].tokens == ["high"]
    assert load_cluster(path, llama_adapter, name="blank").size == 0
    with pytest.raises(ClusterFileError, match="no dictionary 'down'.*blank, up_3"):
        load_cluster(path, llama_adapter, name="down")
    path.write_text("up_10:\n  237682: ['up']\n")
    with pytest.raises(ClusterFileError, match="237682 is out of range.*2 layers x 64"):
        load_cluster(path, llama_adapter)


def test_bad_input_errors(llama_adapter, tmp_path) -> None:
    with pytest.raises(ConceptError, match="'fsat'.*nearest tokens: fast"):
        find_cluster(llama_adapter, "fsat", method="knn", size=5)
    cluster = find_cluster(llama_adapter, "fast", method="knn", size=5).cluster
    path = save_cluster(cluster, tmp_path / "fast.yaml")
    torch.manual_seed(0)
    wider = HFCausalLMAdapter(
        LlamaForCausalLM(
            LlamaConfig(
                vocab_size=128,
                hidden_size=32,
                intermediate_size=96,
                num_hidden_layers=3,
                num_attention_heads=2,
                num_key_value_heads=1,
            )
        ).eval(),
        llama_adapter.tokenizer,
    )
    with pytest.raises(
        ClusterFileError, match="fast.yaml was made for a model with n_layers 2, d_ffn 64.*n_layers 3, d_ffn 96"
    ):
        load_cluster(path, wider)
    with pytest.raises(ClusterFileError, match="not found"):
        load_cluster(tmp_path / "missing.yaml")
    (tmp_path / "broken.yaml").write_text("neurons: [{layer: 1}]\nmethod: knn\nmodel: {n_layers: 2, d_ffn: 64}\n")
    with pytest.raises(ClusterFileError, match=r"broken.yaml: neurons\[0\]"):
        load_cluster(tmp_path / "broken.yaml")


def test_tsne_figure(llama_adapter, tmp_path) -> None:
    search = find_cluster(llama_adapter, "fast", method="kmeans", size=None, n_clusters=4)
    path = plot_tsne(search, tmp_path / "tsne.png", n_clusters=4, max_iter=250)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert all_value_vectors(llama_adapter).shape[0] == len(search.top)
