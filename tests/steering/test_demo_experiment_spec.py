"""The demo's closed-loop experiment (steering.demo.stages): each neuron condition has its own matched
random-neuron control, with that condition's per-layer counts and alpha."""

from __future__ import annotations

import numpy as np
import pytest

from interp.models import checkpoint_path
from interp.token_space import (
    ClusterNeuron,
    NeuronCluster,
    load_cluster,
    random_like,
    save_cluster,
)
from rollouts.metrics import matched_random_controls
from steering.demo.stages import DemoConfig, experiment_spec
from steering.vectors import ConceptVectors, MethodVectors, save_vectors


def test_demo_matches_a_random_control_to_each_neuron_condition(tmp_path):
    out = tmp_path / "demo"
    model = {"n_layers": 4, "d_ffn": 512}
    layouts = {"fast": {0: 4, 1: 6, 2: 4, 3: 6}, "slow": {0: 1, 1: 5, 2: 7, 3: 7}}
    for concept, layout in layouts.items():
        neurons = [ClusterNeuron(layer * 512 + i, layer, i, 0.5) for layer, n in layout.items() for i in range(n)]
        save_cluster(NeuronCluster(concept, "knn", neurons, model), out / "clusters" / f"{concept}.yaml")
    save_vectors(
        ConceptVectors("open", 2, {"residual": MethodVectors(np.ones(128, np.float32), "residual")}),
        out / "vectors" / "open.safetensors",
    )
    spec = experiment_spec(DemoConfig(out=out, quick=True), checkpoint_path(), 2)
    grid = {p.id: p for p in spec.grid()}
    controls = matched_random_controls({i: (p.condition, p.type, dict(p.params)) for i, p in grid.items()})
    assert controls == {"fast@alpha=6.0": ["random_fast@alpha=6.0"], "slow@alpha=6.0": ["random_slow@alpha=6.0"]}
    drawn = {}
    for concept in layouts:
        point = grid[f"random_{concept}@alpha=6.0"]
        assert point.param("alpha") == grid[f"{concept}@alpha=6.0"].param("alpha") == 6.0
        cluster = random_like(load_cluster(spec.resolve(point.param("clusters"))), point.param("seed"))
        assert {layer: len(n) for layer, n in cluster.by_layer().items()} == layouts[concept]
        drawn[concept] = set(cluster.flat_indices)
    assert drawn["fast"] != drawn["slow"]


def test_the_demo_steers_the_sparse_sae_feature_the_contrast_ranks_first(tmp_path):
    """With the shipped checkpoint, the demo adds an SAE-feature condition: the
    shipped sparse SAE found beside the model by its recorded site, the feature whose latent mean
    differs most between the open and close demos, clamped to 4x its mean on the open side."""
    from sae.io import sae_beside_model
    from steering.demo.stages import SAE_CLAMP_FACTOR

    shipped = checkpoint_path().parent / "tiny-vla-default-saes" / "l2-instruction-topk32"
    assert sae_beside_model(checkpoint_path(), 2) == shipped
    # three SAEs of the paper's question read layer 1: the first by name, the paper's encoder-only one
    assert sae_beside_model(checkpoint_path(), 1) == shipped.parent / "l1-instruction-topk32-encoder"
    assert sae_beside_model(checkpoint_path(), 3) is None  # none trained at layer 3
    assert sae_beside_model(checkpoint_path(), 2, positions="state") is None
    rng = np.random.default_rng(0)
    z_a, z_b = rng.random((6, 256)), rng.random((6, 256))
    z_a[:, 77] += 3.0  # the contrast's top feature
    delta = z_a.mean(0) - z_b.mean(0)
    vectors = ConceptVectors(
        "open",
        2,
        {
            "residual": MethodVectors(np.ones(128, np.float32), "residual"),
            "sae:sparse": MethodVectors(delta, "latent", z_a, z_b),
        },
        metadata={"sae:sparse:top_feature": int(np.argmax(np.abs(delta)))},
    )
    out = tmp_path / "demo"
    save_vectors(vectors, out / "vectors" / "open.safetensors")
    spec = experiment_spec(DemoConfig(out=out, quick=True), checkpoint_path(), 2)
    (condition,) = [c for c in spec.conditions if c["type"] == "sae_feature"]
    assert condition["feature"] == 77 and condition["sae"] == str(shipped) and condition["layer"] == 2
    assert condition["alpha"] == [pytest.approx(SAE_CLAMP_FACTOR * z_a[:, 77].mean(), abs=1e-3)]
    # another model (no SAE beside it) gets no such condition
    other = experiment_spec(DemoConfig(out=out, quick=True), tmp_path / "elsewhere" / "model", 2)
    assert not [c for c in other.conditions if c["type"] == "sae_feature"]
