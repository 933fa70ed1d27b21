"""Small samples are marked, not hidden: the open-loop probe resamples demos,
not steps; entanglement intervals from too few episodes and nulls that cannot be exceeded are
flagged in scores.json, the table and the figure; the demo's experiment matches a random control
to each neuron condition."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from interp.token_space import find_cluster
from steering.directions import Contrast, abs_cos, decoded_top_feature
from steering.entanglement import (
    SmallSampleWarning,
    entanglement,
    entanglement_table,
    format_scores,
    informative_null,
    score_marks,
)
from steering.probe_steer import SteerProbeConfig, probe_steer


# ----- the open-loop probe --------------------------------------------------------------------------
@torch.no_grad()
def test_probe_intervals_resample_demos(openvla_adapter, demo_file, tmp_path) -> None:
    """Two demos of two steps each: a bootstrap over demos draws {1,1}, {1,2} or {2,2}, so its pooled
    mean takes the two demo means and their average, and the 2.5 / 97.5 % quantiles of 2000
    resamples are the two demo means (each drawn alone with probability 1/4)."""
    cluster = find_cluster(openvla_adapter, "fast", method="knn", size=10).cluster
    with pytest.warns(UserWarning, match="only 2 demos"):
        report = probe_steer(
            openvla_adapter,
            [("fast", cluster)],
            demo_file,
            tmp_path,
            SteerProbeConfig(alphas=(10.0,), seed=0, max_steps=2),
        )
    assert report["bootstrap"]["unit"] == "demo" and report["bootstrap"]["demos"] == 2
    assert "only 2 demos" in report["bootstrap"]["warning"]
    demos = np.array([d for d, _ in report["logged_steps"]])
    assert len(set(demos)) == 2
    for name in ("unsteered", "fast@10"):
        actions = np.array(report["conditions"][name]["actions"])
        norm = np.linalg.norm(actions[:, :3], axis=1)
        means = sorted(norm[demos == d].mean() for d in set(demos))
        assert report["conditions"][name]["delta_pos_norm"]["ci95"] == pytest.approx(means, abs=1e-6)
    base = np.linalg.norm(np.array(report["conditions"]["unsteered"]["actions"])[:, :3], axis=1)
    steered = np.linalg.norm(np.array(report["conditions"]["fast@10"]["actions"])[:, :3], axis=1)
    change = steered - base
    means = sorted(change[demos == d].mean() for d in set(demos))
    assert report["conditions"]["fast@10"]["vs_unsteered"]["delta_pos_norm_change"]["ci95"] == pytest.approx(
        means, abs=1e-6
    )
    table = (tmp_path / "probe.txt").read_text()
    assert "2 demos" in table and "bootstrap over demos" in table and "warning: only 2 demos" in table
    assert json.loads((tmp_path / "probe.json").read_text())["bootstrap"]["demos"] == 2


# ----- entanglement ----------------------------------------------------------------------------------
def test_one_episode_per_task_gives_no_interval_and_a_warning():
    rng = np.random.default_rng(0)
    u = Contrast("open", rng.normal(size=(1, 6)), rng.normal(size=(1, 6)))
    v = Contrast("front", rng.normal(size=(1, 6)), rng.normal(size=(1, 6)))
    with pytest.warns(SmallSampleWarning, match="1 episode"):
        result = entanglement(u, v, bootstrap=100, null_samples=100)
    # Today: [E, E], as if E had no uncertainty. Every resample of one episode is that episode:
    boot = [abs_cos(u.resampled(rng), v.resampled(rng)) for _ in range(20)]
    assert max(boot) - min(boot) < 1e-12 and boot[0] == pytest.approx(result["E"])
    assert result["ci95"] is None and result["ci95_status"] == "too_few_episodes"
    assert result["episodes"] == {"open": [1, 1], "front": [1, 1]}


def test_few_episodes_are_flagged_and_enough_are_not():
    rng = np.random.default_rng(1)
    few = [Contrast(c, rng.normal(size=(3, 6)) + 1, rng.normal(size=(3, 6))) for c in ("a", "b")]
    with pytest.warns(SmallSampleWarning, match="few episodes"):
        assert entanglement(*few, bootstrap=100, null_samples=200)["ci95_status"] == "few_episodes"
    many = [Contrast(c, rng.normal(size=(30, 6)) + 1, rng.normal(size=(30, 6))) for c in ("a", "b")]
    result = entanglement(*many, bootstrap=100, null_samples=200)
    assert result["ci95_status"] == "ok" and result["ci95_warning"] is None


def decoded_contrasts(rng, n=12):
    """Latents whose feature 0 varies hugely from episode to episode in both concepts: under any
    labels (and any resample) the top |delta z| feature is 0, so both decoded directions are
    +-W_dec[0] and |cos| = 1 whatever the truth."""
    w_dec = rng.normal(size=(6, 8))

    def latents(shift: int) -> np.ndarray:
        z = rng.normal(0, 0.1, size=(n, 6))
        z[:, 0] += rng.normal(0, 100, size=n)
        z[:, shift] += 1.0
        return z

    return (
        Contrast("open", latents(1), latents(2), decoded_top_feature(w_dec)),
        Contrast("front", latents(3), latents(4), decoded_top_feature(w_dec)),
        w_dec,
    )


def test_a_null_that_cannot_be_exceeded_is_uninformative():
    rng = np.random.default_rng(2)
    u, v, _ = decoded_contrasts(rng)
    # The null computed by hand: shuffle the labels and recompute both decoded directions.
    check = np.random.default_rng(9)
    by_hand = np.array([abs_cos(u.label_shuffled(check), v.label_shuffled(check)) for _ in range(200)])
    assert np.mean(by_hand >= 1 - 1e-9) > 0.05 and np.quantile(by_hand, 0.95) == pytest.approx(1.0)
    with pytest.warns(SmallSampleWarning, match="shuffled-label null is uninformative"):
        result = entanglement(u, v, bootstrap=50, null_samples=200)
    shuffled = result["null_shuffled_labels"]
    at_one = round(shuffled["min_attainable_p"] * 201) - 1  # (1 + #null at 1) / (1 + N)
    assert shuffled["uninformative"] and shuffled["p95"] == pytest.approx(1.0) and at_one >= 0.05 * 200
    assert "no E can exceed it" in shuffled["note"]
    assert informative_null(result) == ("null_random", result["null_random"])
    assert not result["null_random"]["uninformative"]
    score = {"method": "sae:finetuned:dec", "space": "residual", **result}
    table = format_scores([score])
    assert "1.000 uninformative | –" in table and "shuffled-label null is uninformative" in table
    assert "shuffled null uninformative" in score_marks(score)


def test_an_ordinary_null_is_informative():
    rng = np.random.default_rng(3)
    shared = rng.normal(size=16) * 4
    make = lambda name: Contrast(name, rng.normal(size=(30, 16)) + shared / 2, rng.normal(size=(30, 16)) - shared / 2)  # noqa: E731
    result = entanglement(make("u"), make("v"), bootstrap=50, null_samples=300)
    assert not result["null_shuffled_labels"]["uninformative"] and result["null_shuffled_labels"]["note"] is None
    assert informative_null(result)[0] == "null_shuffled_labels" and score_marks(result) == []


def test_scores_json_table_and_figure_carry_the_marks(tmp_path):
    from steering.vectors import ConceptVectors, MethodVectors, save_vectors

    rng = np.random.default_rng(4)
    u, v, w_dec = decoded_contrasts(rng)
    one_a, one_b = rng.normal(size=(1, 8)), rng.normal(size=(1, 8))
    for c, extra in ((u, one_a), (v, one_b)):
        cv = ConceptVectors(c.concept, 2)
        cv.methods["sae:ft:dec"] = MethodVectors(c.direction(), "residual", c.a, c.b, w_dec)
        cv.methods["residual"] = MethodVectors(extra[0] - 0.5, "residual", extra, extra - 1.0)  # one episode a task
        save_vectors(cv, tmp_path / "v" / f"{c.concept}.safetensors")
    with pytest.warns(SmallSampleWarning):
        table = entanglement_table(
            sorted((tmp_path / "v").glob("*.safetensors")),
            [("open", "front")],
            tmp_path / "out",
            bootstrap=50,
            null_samples=200,
        )
    saved = json.loads((tmp_path / "out" / "scores.json").read_text())
    by_method = {s["method"]: s for s in saved["scores"]}
    assert by_method["sae:ft:dec"]["null_shuffled_labels"]["uninformative"] is True
    assert by_method["residual"]["ci95"] is None and by_method["residual"]["ci95_status"] == "too_few_episodes"
    assert len(saved["warnings"]) == len(table["warnings"]) >= 2
    markdown = (tmp_path / "out" / "scores.md").read_text()
    assert "n/a (too few episodes)" in markdown and "uninformative" in markdown
    assert Path(tmp_path / "out" / "entanglement_residual.png").stat().st_size > 1000
