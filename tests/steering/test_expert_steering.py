"""Steering specs that reach a flow-matching policy's action expert (``expert``, ``site``, ``steps``,
``chunk``): checked before the first episode against a micro tiny pi0.5, and applied where they say."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from interp.adapters.tiny_vla import pi05_adapter
from interp.hooks import Site, capture
from steering.experiment.conditions import load_steer_intervention
from steering.experiment.spec import SpecError
from steering.experiment.validation import check_condition_against, check_raw_condition
from steering.vectors import ConceptVectors, MethodVectors, load_vectors, save_vectors

STEPS, CHUNK = 3, 4


@pytest.fixture(scope="module")
def adapter(micro_pi05):
    return pi05_adapter(micro_pi05())


@pytest.fixture(scope="module")
def vectors(tmp_path_factory):
    folder = tmp_path_factory.mktemp("vectors")
    for name, width in (("action", 32), ("knowledge", 64)):
        direction = np.random.default_rng(width).normal(size=width).astype(np.float32)
        save_vectors(ConceptVectors("c", 1, {"residual": MethodVectors(direction, "residual")}), folder / f"{name}.st")
    return folder


def _check(adapter, vectors, **keys) -> None:
    condition = {"type": "vector", "vectors": str(vectors / "action.st"), "alpha": 1.0, **keys}
    check_condition_against(adapter, condition, "spec.yaml: conditions[0]", str, "the model")


def test_an_action_expert_window_fits_the_model(adapter, vectors) -> None:
    _check(adapter, vectors, expert="action", steps="first:2", chunk=[0, 3], positions="action")
    _check(adapter, vectors, expert="action", steps=[3])


@pytest.mark.parametrize(
    ("keys", "message"),
    [
        ({"expert": "nope"}, r"key 'expert' is 'nope'; expected one of knowledge, action"),
        ({"expert": "action", "steps": [4]}, r"key 'steps'.*1\.\.3.*denoises in 3 steps"),
        ({"expert": "action", "chunk": [4]}, r"key 'chunk' has 4; expected chunk positions 0\.\.3"),
        ({"steps": "first:1"}, r"key 'steps': denoising steps and chunk positions exist only in an action expert"),
        ({"expert": "knowledge"}, r"is 32 wide; expected 64"),
        ({"expert": "action", "layer": 2}, r"key 'layer' is 2; expected a block index 0\.\.1"),
    ],
)
def test_a_window_the_model_does_not_have_is_refused_naming_the_key(adapter, vectors, keys, message) -> None:
    with pytest.raises(SpecError, match=message):
        _check(adapter, vectors, **keys)


@pytest.mark.parametrize(
    ("key", "value"), [("steps", "some"), ("steps", [0]), ("chunk", [-1]), ("chunk", "0"), ("site", "keys")]
)
def test_window_keys_of_the_wrong_type_are_refused_before_loading(key, value) -> None:
    condition = {"name": "fast", "type": "vector", "vectors": "v.st", "alpha": 1.0, key: value}
    with pytest.raises(SpecError, match=rf"spec.yaml: conditions\[0\] \('fast'\) key '{key}'"):
        check_raw_condition(condition, 0, "spec.yaml")


def test_a_steering_spec_file_adds_its_vector_at_the_steps_and_chunk_positions_it_names(adapter, vectors, tmp_path):
    spec = tmp_path / "faster.yaml"
    spec.write_text(
        "type: vector\nvectors: action.st\nmethod: residual\nexpert: action\nlayer: 1\n"
        "steps: [2]\nchunk: [0]\npositions: action\nalpha: 3\n".replace("action.st", str(vectors / "action.st"))
    )
    make, identity = load_steer_intervention(spec, adapter)
    assert identity["condition"]["steps"] == [2]
    rng = np.random.default_rng(0)
    observation = {
        "agentview_image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        "robot0_eye_in_hand_image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        "robot_states": rng.uniform(-0.9, 0.9, 9),
    }
    converted, noise = adapter.observation_fn(observation), torch.randn(1, CHUNK, 7)
    site = Site("resid", 1, "action")
    with capture(adapter, [site], positions="all", phase="every_step") as plain:
        adapter.chunk_rows([converted], ["turn on the stove"], noise)
    with make(), capture(adapter, [site], positions="all", phase="every_step") as steered:
        adapter.chunk_rows([converted], ["turn on the stove"], noise)
    before, after = [[r.value[0] for r in cap.records] for cap in (plain, steered)]
    direction = torch.as_tensor(load_vectors(vectors / "action.st").methods["residual"].direction).float()
    torch.testing.assert_close(after[0], before[0], rtol=0, atol=0)  # step 1: outside the window
    delta = after[1] - before[1]  # step 2: chunk position 0 moved by alpha x the direction, no other
    torch.testing.assert_close(delta[0], 3.0 * direction, rtol=0, atol=1e-5)
    assert float(delta[1:].abs().max()) == 0.0
