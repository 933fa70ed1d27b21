"""Matched random-neuron controls: each neuron condition gets its own random
set with its per-layer counts and alpha, the spec can say which condition a control is matched to,
ambiguity is refused, and every report row names its control and says what the condition was."""

from __future__ import annotations

import re

import numpy as np
import pytest

from interp.token_space import (
    ClusterNeuron,
    NeuronCluster,
    load_cluster,
    random_like,
    save_cluster,
)
from rollouts.metrics import (
    episode_metrics,
    matched_random_controls,
    paired_comparison,
    summarize_experiment,
)
from steering.experiment.report import _summary_table, describe_condition
from steering.experiment.spec import SpecError
from steering.experiment.validation import parse_spec

MODEL = {"n_layers": 4, "d_ffn": 512}


def cluster(concept: str, layers: dict[int, int], start: int = 0) -> NeuronCluster:
    neurons, offset = [], start
    for layer, count in layers.items():
        for i in range(count):
            neuron = offset + i
            neurons.append(
                ClusterNeuron(layer * 512 + neuron, layer, neuron, round(1.0 - 0.01 * len(neurons), 3), [concept])
            )
        offset += count
    return NeuronCluster(concept, "knn", neurons, dict(MODEL))


@pytest.fixture
def clusters(tmp_path):
    save_cluster(cluster("fast", {0: 4, 1: 6, 2: 4, 3: 6}), tmp_path / "fast.yaml")
    save_cluster(cluster("slow", {0: 1, 1: 5, 2: 7, 3: 7}, start=100), tmp_path / "slow.yaml")
    return tmp_path


def spec_with(conditions: list[dict], where) -> object:
    return parse_spec(
        {
            "model": "expert",
            "tasks": ["stove_on"],
            "episodes": 2,
            "conditions": [
                {"name": "unsteered", "type": "unsteered"},
                {"name": "fast", "type": "neurons", "clusters": "fast.yaml", "alpha": [6.0]},
                {"name": "slow", "type": "neurons", "clusters": "slow.yaml", "alpha": [6.0]},
                *conditions,
            ],
        },
        where / "spec.yaml",
    )


def grid_controls(spec) -> dict[str, list[str]]:
    return matched_random_controls({p.id: (p.condition, p.type, dict(p.params)) for p in spec.grid()})


def test_matched_to_gives_each_neuron_condition_its_own_control(clusters):
    spec = spec_with(
        [
            {"name": "random_fast", "type": "random_neurons", "matched_to": "fast", "seed": 3},
            {"name": "random_slow", "type": "random_neurons", "matched_to": "slow", "seed": 3},
        ],
        clusters,
    )
    assert grid_controls(spec) == {
        "fast@alpha=6.0": ["random_fast@alpha=6.0"],
        "slow@alpha=6.0": ["random_slow@alpha=6.0"],
    }
    points = {p.id: p for p in spec.grid()}
    for name, concept in (("random_fast", "fast"), ("random_slow", "slow")):
        point = points[f"{name}@alpha=6.0"]
        assert point.param("alpha") == 6.0 and point.param("clusters") == f"{concept}.yaml"
        # The set the intervention draws has the matched cluster's per-layer counts, none of its neurons.
        source = load_cluster(spec.resolve(point.param("clusters")))
        drawn = random_like(source, point.param("seed"))
        count = lambda c: {layer: len(ns) for layer, ns in c.by_layer().items()}  # noqa: E731
        assert count(drawn) == count(source) and not set(drawn.flat_indices) & set(source.flat_indices)
    assert spec.conditions[3] == {"name": "random_fast", "type": "random_neurons", "matched_to": "fast", "seed": 3}


def test_the_old_demo_control_matches_fast_only(clusters):
    """The demo drew one random set with fast's counts and reported it as slow's control too."""
    spec = spec_with([{"name": "random", "type": "random_neurons", "clusters": "fast.yaml", "alpha": [6.0]}], clusters)
    assert grid_controls(spec) == {"fast@alpha=6.0": ["random@alpha=6.0"], "slow@alpha=6.0": []}


@pytest.mark.parametrize(
    "condition, message",
    [
        (
            {"name": "r", "type": "random_neurons", "matched_to": "fastt"},
            "matched_to 'fastt' must name a neurons condition; the spec's neurons conditions: fast, slow",
        ),
        ({"name": "r", "type": "random_neurons", "matched_to": "unsteered"}, "must name a neurons condition"),
        ({"name": "r", "type": "random_neurons", "matched_to": "fast", "alpha": [6.0]}, "remove 'alpha'"),
    ],
)
def test_matched_to_errors_name_the_condition_and_the_fix(clusters, condition, message):
    with pytest.raises(SpecError, match=re.escape(message)):
        spec_with([condition], clusters)


def test_two_controls_for_one_condition_are_refused(clusters):
    with pytest.raises(
        SpecError,
        match=r"'fast@alpha=6.0' has 2 matched random controls \(r1@alpha=6.0, "
        r"r2@alpha=6.0\)",
    ):
        spec_with(
            [
                {"name": "r1", "type": "random_neurons", "matched_to": "fast", "seed": 1},
                {"name": "r2", "type": "random_neurons", "clusters": "fast.yaml", "alpha": [6.0], "seed": 2},
            ],
            clusters,
        )


# ----- summaries and the report ------------------------------------------------------------------------
def episode(point: str, kind: str, params: dict, i: int, speed: float) -> dict:
    steps = 20
    eef = np.outer(np.arange(steps + 1) * speed, [1.0, 0.0, 0.0]) + [0.0, 0.0, 0.2]
    return {
        "condition": point,
        "condition_name": point.split("@")[0],
        "condition_type": kind,
        "params": params,
        "task": "stove_on",
        "style": "",
        "episode": i,
        "success": True,
        "error": None,
        "eef_positions": eef.tolist(),
        "metrics": episode_metrics(eef, np.zeros((steps, 7))),
    }


def run_records(speeds: dict[str, list[float]]) -> list[dict]:
    kinds = {
        "unsteered": ("unsteered", {}),
        "fast@alpha=6.0": ("neurons", {"clusters": "fast.yaml", "alpha": 6.0}),
        "slow@alpha=6.0": ("neurons", {"clusters": "slow.yaml", "alpha": 6.0}),
        "random_fast@alpha=6.0": (
            "random_neurons",
            {"clusters": "fast.yaml", "alpha": 6.0, "seed": 0, "matched_to": "fast"},
        ),
        "random_slow@alpha=6.0": (
            "random_neurons",
            {"clusters": "slow.yaml", "alpha": 6.0, "seed": 0, "matched_to": "slow"},
        ),
    }
    return [
        episode(point, *kinds[point], i, speed) for point, values in speeds.items() for i, speed in enumerate(values)
    ]


SPEEDS = {
    "unsteered": [0.010, 0.011, 0.009, 0.012],
    "fast@alpha=6.0": [0.006, 0.008, 0.005, 0.007],
    "slow@alpha=6.0": [0.007, 0.009, 0.008, 0.006],
    "random_fast@alpha=6.0": [0.011, 0.010, 0.010, 0.012],
    "random_slow@alpha=6.0": [0.004, 0.006, 0.005, 0.004],
}


def test_summary_compares_each_neuron_condition_with_its_own_control():
    summary = summarize_experiment(run_records(SPEEDS))
    against = {
        (c["condition"], c["baseline"]): c for c in summary["comparisons"] if c["baseline_kind"] == "matched_random"
    }
    assert sorted(against) == [("fast@alpha=6.0", "random_fast@alpha=6.0"), ("slow@alpha=6.0", "random_slow@alpha=6.0")]
    assert summary["conditions"]["slow@alpha=6.0"]["matched_controls"] == ["random_slow@alpha=6.0"]
    # The numbers are slow's pairs against random_slow's (by hand), not against random_fast's.
    got = against[("slow@alpha=6.0", "random_slow@alpha=6.0")]["displacement_per_step"]
    expected = paired_comparison(SPEEDS["slow@alpha=6.0"], SPEEDS["random_slow@alpha=6.0"])
    assert got["mean_difference"] == pytest.approx(
        np.mean(np.subtract(SPEEDS["slow@alpha=6.0"], SPEEDS["random_slow@alpha=6.0"]))
    )
    assert got["p_paired_t"] == pytest.approx(expected["p_paired_t"])


def test_report_rows_name_their_control_and_what_the_condition_was(clusters):
    summary = summarize_experiment(run_records(SPEEDS))
    table = _summary_table(summary, {"base_dir": str(clusters)})
    rows = {re.sub("<.*?>", "", r.split("</td>")[0]): r for r in table.split("<tr>")[2:]}
    assert "vs <b>random_fast@alpha=6.0</b>" in rows["fast@alpha=6.0"]
    assert "vs <b>random_slow@alpha=6.0</b>" in rows["slow@alpha=6.0"]
    assert "random_fast" not in rows["slow@alpha=6.0"]
    fast = re.sub("<.*?>", "", rows["fast@alpha=6.0"])
    assert "clusters fast.yaml" in fast and "concept 'fast' (knn), 20 neurons (L0: 4, L1: 6, L2: 4, L3: 6)" in fast
    assert "alpha 6.0" in fast
    random_slow = re.sub("<.*?>", "", rows["random_slow@alpha=6.0"])
    assert "per-layer counts of slow.yaml (L0: 1, L1: 5, L2: 7, L3: 7)" in random_slow
    assert "matched to slow@alpha=6.0" in random_slow


def test_one_pair_is_not_coloured_and_says_why():
    summary = summarize_experiment(run_records({"unsteered": [0.010], "fast@alpha=6.0": [0.020]}))
    table = _summary_table(summary)
    fast = [r for r in table.split("<tr>") if r.startswith("<td>fast@")][0]
    cells = fast.split("<td")
    vs_unsteered = cells[6]
    assert vs_unsteered.startswith(" class='ns'") and "CI n/a" in vs_unsteered and "p<sub>t</sub> n/a" in vs_unsteered
    assert "1 pair: needs at least 2" in vs_unsteered
    assert "no matched random control in this run" in cells[7]


def test_a_cell_is_coloured_when_test_and_interval_agree():
    n = 10
    rng = np.random.default_rng(0)
    base = list(0.010 + rng.normal(0, 0.0005, n))
    summary = summarize_experiment(run_records({"unsteered": base, "fast@alpha=6.0": [b + 0.003 for b in base[::-1]]}))
    comp = next(c for c in summary["comparisons"] if c["baseline"] == "unsteered")["displacement_per_step"]
    assert comp["p_paired_t"] < 0.05 and comp["difference_ci95"][0] > 0 and comp["significant"]
    table = _summary_table(summary)
    fast = [r for r in table.split("<tr>") if r.startswith("<td>fast@")][0]
    assert fast.split("<td")[6].startswith(" class='up'")


def test_describe_vector_and_sae_conditions(tmp_path):
    from steering.vectors import ConceptVectors, MethodVectors, save_vectors

    save_vectors(
        ConceptVectors("open", 2, {"residual": MethodVectors(np.ones(8, np.float32), "residual")}),
        tmp_path / "open.safetensors",
    )
    text = re.sub(
        "<.*?>",
        "",
        describe_condition("vector", {"vectors": "open.safetensors", "method": "residual", "alpha": 2.0}, tmp_path),
    )
    assert text == "vectors open.safetensors · concept 'open' · method residual · layer 2 · alpha 2.0"
    sae = re.sub(
        "<.*?>", "", describe_condition("sae_feature", {"sae": "saes/vla_ft", "feature": 5, "value": 40.0, "layer": 2})
    )
    assert sae == "SAE vla_ft · feature 5 set to 40.0 · after block 2"
    missing = re.sub("<.*?>", "", describe_condition("neurons", {"clusters": "gone.yaml", "alpha": 4}, tmp_path))
    assert missing == "clusters gone.yaml · alpha 4"
