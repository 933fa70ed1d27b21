"""Experiment conditions `vector` and `sae_feature` on the shipped tiny VLA: the spec's condition
is applied in closed loop exactly as the same intervention applied by hand."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from interp.adapters.inspect import load_adapter
from interp.interventions import SAEFeature, VectorAdd
from interp.models import checkpoint_path
from rollouts.episode import make_env, run_episode
from sae.io import load_sae
from steering.experiment.run import run_experiment
from steering.experiment.validation import parse_spec
from steering.vectors import ConceptVectors, MethodVectors, save_vectors

LAYER, STEPS, SEED = 2, 12, 3


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    from sae_lens import StandardTrainingSAE, StandardTrainingSAEConfig

    root = tmp_path_factory.mktemp("conditions")
    d = load_adapter(checkpoint_path()).d_model
    direction = np.random.default_rng(0).normal(size=d).astype(np.float32)
    save_vectors(
        ConceptVectors("open", LAYER, {"residual": MethodVectors(direction, "residual")}), root / "open.safetensors"
    )
    torch.manual_seed(0)
    StandardTrainingSAE(StandardTrainingSAEConfig(d_in=d, d_sae=64, l1_coefficient=1.0)).save_inference_model(
        root / "sae"
    )
    return root, direction


def _by_hand(intervention) -> list:
    adapter = load_adapter(checkpoint_path())
    env = make_env("tabletop", "stove_on", image_size=64, max_steps=STEPS)
    try:
        with intervention(adapter):
            return run_episode(adapter, env, SEED, env.instruction)["actions"]
    finally:
        env.close()


def test_vector_and_sae_feature_conditions_match_the_interventions_applied_by_hand(tmp_path, artifacts):
    root, direction = artifacts
    spec = parse_spec(
        {
            "name": "conditions",
            "model": str(checkpoint_path()),
            "tasks": ["stove_on"],
            "episodes": 1,
            "seed": SEED,
            "max_steps": STEPS,
            "image_size": 64,
            "gifs": 0,
            "conditions": [
                {"name": "unsteered", "type": "unsteered"},
                {
                    "name": "open_vector",
                    "type": "vector",
                    "vectors": str(root / "open.safetensors"),
                    "method": "residual",
                    "alpha": [4.0],
                    "layer": LAYER,
                },
                {
                    "name": "feature",
                    "type": "sae_feature",
                    "sae": str(root / "sae"),
                    "feature": 5,
                    "alpha": 40.0,
                    "layer": LAYER,
                },
            ],
        }
    )
    run_experiment(spec, tmp_path / "run", workers=1, quiet=True)
    records = {
        json.loads(line)["condition"]: json.loads(line)
        for line in (tmp_path / "run" / "episodes.jsonl").read_text().splitlines()
    }
    by_name = {name.split("@")[0]: rec for name, rec in records.items()}
    assert sorted(by_name) == ["feature", "open_vector", "unsteered"], sorted(records)
    assert all(rec["error"] is None for rec in by_name.values())
    unsteered = np.array(by_name["unsteered"]["actions"])
    vector = _by_hand(lambda a: VectorAdd(LAYER, torch.as_tensor(direction), 4.0).apply(a))
    feature = _by_hand(lambda a: SAEFeature(LAYER, load_sae(root / "sae"), 5, 40.0).apply(a))
    np.testing.assert_allclose(by_name["open_vector"]["actions"], vector, atol=1e-5)
    np.testing.assert_allclose(by_name["feature"]["actions"], feature, atol=1e-5)
    for steered in (vector, feature):  # and each one did change what the robot does
        assert np.abs(np.array(steered)[: len(unsteered)] - unsteered[: len(steered)]).max() > 1e-3
