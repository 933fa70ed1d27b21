"""Linear probes: a label planted linearly in synthetic activations is found while its control task
stays at chance; splits never share an episode; and on the shipped tiny VLA over real demos
collected here, the saved direction is a steering vector `VectorAdd` applies."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from interp.probes import (
    ProbeConfig,
    ProbeError,
    control_labels,
    episode_folds,
    probe_cell,
    probe_demos,
    probe_directions,
)


def _synthetic(planted: float, seed: int = 0, episodes: int = 24, frames: int = 8, width: int = 32):
    """Frames of episodes whose binary label (one per episode) is planted along one direction."""
    rng = np.random.default_rng(seed)
    episode = np.repeat(np.arange(episodes), frames)
    label = np.repeat(rng.permutation(np.arange(episodes) % 2), frames)
    direction = rng.normal(size=width)
    direction /= np.linalg.norm(direction)
    per_episode = np.repeat(0.5 * rng.normal(size=(episodes, width)), frames, axis=0)  # what makes episodes differ
    x = per_episode + 0.3 * rng.normal(size=(len(episode), width)) + planted * np.outer(label * 2 - 1, direction)
    return x, np.where(label == 1, "fast", "slow"), episode, direction


@pytest.mark.parametrize("classifier", ["ridge", "logistic"])
def test_a_planted_label_is_found_and_its_control_stays_at_chance(classifier):
    x, y, episodes, _ = _synthetic(planted=2.0)
    cell = probe_cell(x, y, episodes, "class", ProbeConfig(classifier=classifier, resamples=300))
    assert cell["score"] > 0.95
    assert abs(cell["control"] - 0.5) < 0.2, "random labels of held-out episodes cannot be predicted"
    assert cell["control_train"] > 0.8, "yet the probe fits them on its training episodes: it can memorise"
    assert cell["selective"] and cell["selectivity_ci95"][0] > 0.3


def test_no_label_no_selectivity():
    x, y, episodes, _ = _synthetic(planted=0.0, seed=3)
    cell = probe_cell(x, y, episodes, "class", ProbeConfig(resamples=300))
    assert cell["score"] < 0.75 and not cell["selective"]


def test_a_planted_value_is_found_by_ridge():
    x, y, episodes, direction = _synthetic(planted=0.0, seed=5)
    value = x @ direction + 0.05 * np.random.default_rng(1).normal(size=len(x))
    cell = probe_cell(x, value, episodes, "value", ProbeConfig(resamples=200))
    assert cell["score"] > 0.9 and cell["selective"]
    assert cell["control"] < 0.2


def test_folds_never_split_an_episode_and_cover_every_frame():
    episodes = np.repeat(np.arange(7), 5)
    folds = episode_folds(episodes, 3, seed=2)
    assert len(folds) == 3
    tested = np.concatenate([test for _, test in folds])
    assert sorted(tested.tolist()) == list(range(len(episodes)))
    for train, test in folds:
        assert not set(episodes[train]) & set(episodes[test])
    with pytest.raises(ProbeError, match="at least 2 episodes"):
        episode_folds(np.zeros(4, int), 3)


def test_the_control_task_keeps_the_labels_structure():
    episodes = np.repeat(np.arange(6), 4)
    labels = np.array(["begin", "begin", "end", "end"] * 6)
    control = control_labels(labels, episodes, seed=0)
    runs = control.reshape(12, 2)
    assert (runs[:, 0] == runs[:, 1]).all(), "constant over each run of the real label"
    assert sorted(control.tolist()) == sorted(labels.tolist()), "same classes and frequencies"
    assert not np.array_equal(control, labels)


def test_the_direction_points_from_the_rest_to_its_class():
    x, y, _, direction = _synthetic(planted=2.0)
    found = probe_directions(x, y, "class", 1.0)
    assert set(found) == {"probe:fast", "probe:slow"}
    fast = found["probe:fast"]
    assert float(fast @ direction) / np.linalg.norm(fast) > 0.5
    gap = x[y == "fast"].mean(0) - x[y == "slow"].mean(0)
    assert float(fast @ gap) > 0 and np.allclose(found["probe:slow"], -fast)


# ---- the shipped model on real demos ---------------------------------------------------------
@pytest.fixture(scope="module")
def speed_demos(tmp_path_factory):
    from rollouts.collect import CollectJob, collect

    root = tmp_path_factory.mktemp("probe_demos")
    for style in ("quickly", "slowly"):
        collect(CollectJob("stove_on", style, 3, 21, root / f"stove_on_{style}.hdf5", image_size=64))
    return root


def test_probe_command_on_the_shipped_model_writes_a_direction_vectoradd_uses(speed_demos, tmp_path, capsys):
    from interp.adapters.inspect import load_adapter
    from interp.interventions import VectorAdd, demonstration_steps
    from steering.cli import main
    from steering.vectors import load_vectors

    out = tmp_path / "probes"
    try:
        main(
            [
                "probe",
                "tiny-vla-default",
                "--demos",
                str(speed_demos),
                "--out",
                str(out),
                "--labels",
                "speed,height,phase",
                "--layers",
                "0,3",
                "--stride",
                "4",
                "--folds",
                "3",
                "--resamples",
                "100",
                "--quiet",
            ]
        )
    except SystemExit as done:
        assert not done.code
    report = json.loads((out / "probes.json").read_text())
    assert report["episodes"] == 6 and report["positions"] == ["instruction", "image", "state", "all"]
    speed = report["labels"]["speed"]
    assert speed["classes"] == ["quickly", "slowly"] and len(speed["cells"]) == 2 * 4
    words = [c for c in speed["cells"] if c["positions"] == "instruction"]
    assert all(c["score"] == 1.0 for c in words), "the speed word is in the instruction"
    assert "skipped" in report["labels"]["height"]
    assert (out / "probes.png").read_bytes()[:4] == b"\x89PNG"
    assert "speed" in capsys.readouterr().out

    vectors = load_vectors(speed["direction_file"])
    adapter = load_adapter("tiny-vla-default")
    assert vectors.layer == speed["best"]["layer"] and set(vectors.methods) == {"probe:quickly", "probe:slowly"}
    direction = torch.as_tensor(vectors.methods["probe:quickly"].direction, dtype=torch.float32)
    assert direction.shape == (adapter.d_model,) and float(direction.norm()) > 0
    step = demonstration_steps(next(speed_demos.glob("*slowly*")), max_demos=1, max_steps=1)[0]
    plain = adapter.act(step.observation, step.instruction)
    with VectorAdd(vectors.layer, direction, 8.0, positions=vectors.metadata["positions"]).apply(adapter):
        steered = adapter.act(step.observation, step.instruction)
    assert np.isfinite(steered).all() and not np.array_equal(plain, steered)


def test_unknown_labels_are_refused_by_name(speed_demos, tmp_path):
    from interp.adapters.inspect import load_adapter

    with pytest.raises(ProbeError, match="labels \\['colour'\\].*speed, height, task"):
        probe_demos(load_adapter("tiny-vla-default"), speed_demos, tmp_path, ProbeConfig(labels=("colour",)))
