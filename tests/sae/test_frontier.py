"""The sweep's mode and k axes, held-out PCA, action fidelity per point, and the
one frontier over sweeps (table, figure, goal marks)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from interp.activations import ActivationStore
from sae.finetune import FinetuneConfig
from sae.frontier import GOAL, meets_goal, sae_frontier_rows
from sae.metrics import pca_baseline, pca_heldout_curve
from sae.sweep import SweepConfig, run_sweep
from vla_steer.errors import ModelError

PNG = b"\x89PNG\r\n\x1a\n"
GRID = dict(lrs=(1e-3,), normalizations=("none",), base=FinetuneConfig(epochs=1, batch_size=256, log_every=2))


def test_heldout_pca_is_fitted_on_one_store_and_scored_on_another(tmp_path, make_store, make_codes):
    fit_x, score_x = make_codes(600, seed=4), make_codes(300, seed=5, offset=2.5)
    fit, score = make_store(tmp_path / "fit.h5", fit_x), make_store(tmp_path / "score.h5", score_x)
    with ActivationStore(fit) as f, ActivationStore(score) as s:
        curve, same = pca_heldout_curve(f, s), pca_heldout_curve(s, s)
        in_sample = pca_baseline(s, [4, 16])["explained_variance"]
    mean = fit_x.astype(np.float64).mean(0)
    vectors = np.linalg.eigh(np.cov((fit_x - mean).T))[1][:, ::-1]
    for k in (1, 4, 16):
        p = vectors[:, :k]
        x_hat = mean + (score_x - mean) @ p @ p.T  # numpy, written out
        expected = 1 - ((score_x - x_hat) ** 2).sum() / ((score_x - score_x.mean(0)) ** 2).sum()
        assert curve[k - 1] == pytest.approx(expected, abs=1e-6)
    assert same[3] == pytest.approx(in_sample[4], abs=1e-9) and same[15] == pytest.approx(in_sample[16], abs=1e-9)
    # PCA in-sample is the best affine k-subspace, so another store's mean and components capture
    # less at every k < d; with all d components any data is reconstructed (1.0 up to rounding,
    # which was once asserted to stay below 1 and did not under another BLAS summation order).
    assert all(c < s - 1e-3 for c, s in zip(curve[:4], same[:4]))
    assert curve[-1] == pytest.approx(1.0) and same[-1] == pytest.approx(1.0)


def test_sweep_mode_and_k_axes_resume_and_write_the_frontier(tmp_path, other_bases, vla_store):
    config = SweepConfig(**GRID, modes=("encoder", "full"), ks=(2, 4))
    out = tmp_path / "topk"
    first = run_sweep(other_bases / "topk", vla_store, out, config, eval_acts=vla_store, quiet=True)
    assert first.ran == ["lr0.001_k2_none", "lr0.001_k4_none", "lr0.001_k2_none_full", "lr0.001_k4_none_full"]
    with open(out / "results.csv") as f:
        rows = {r["name"]: r for r in csv.DictReader(f)}
    assert float(rows["lr0.001_k2_none"]["l0"]) == pytest.approx(2.0) and rows["lr0.001_k4_none_full"]["mode"] == "full"
    curve = json.loads((out / "sweep.json").read_text())["pca_explained_variance"]
    assert float(rows["lr0.001_k2_none"]["pca_ev@l0"]) == pytest.approx(curve[1])
    for name in ("frontier.md", "frontier.csv"):
        assert (out / name).is_file()
    assert (out / "frontier.png").read_bytes()[:8] == PNG
    again = run_sweep(other_bases / "topk", vla_store, out, config, eval_acts=vla_store, quiet=True)
    assert not again.ran and len(again.skipped) == 4
    with pytest.raises(ModelError, match=r"--ks 8: the number of active latents .* fine-tunes as jumprelu"):
        run_sweep(
            other_bases / "jumprelu", vla_store, tmp_path / "jr", SweepConfig(**GRID, ks=(8,), l1s=(0.5,)), quiet=True
        )
    assert not (tmp_path / "jr").exists()


def test_frontier_merges_sweeps_and_marks_the_goal(tmp_path, other_bases, vla_store, capsys):
    from steering.cli import main

    run_sweep(other_bases / "topk", vla_store, tmp_path / "a", SweepConfig(**GRID), eval_acts=vla_store, quiet=True)
    run_sweep(
        other_bases / "jumprelu",
        vla_store,
        tmp_path / "b",
        SweepConfig(**GRID, l1s=(0.5,), modes=("scratch",)),
        eval_acts=vla_store,
        quiet=True,
    )
    rows = sae_frontier_rows([tmp_path / "a", tmp_path / "b"])
    assert [(r["sweep"], r["architecture"], r["mode"]) for r in rows] == [
        ("a", "topk", "encoder"),
        ("b", "jumprelu", "scratch"),
    ]
    assert rows[0]["sparsity"] == "k 4" and rows[1]["sparsity"] == "l0_coefficient 0.5"
    assert rows[0]["recovered_vs_mean"] is None and rows[0]["goal"] is False  # no fidelity: not the goal
    with pytest.raises(SystemExit) as done:
        main(["sae", "frontier", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "f")])
    assert done.value.code in (0, None) and "2 points, 0 meet the goal" in capsys.readouterr().out
    assert len((tmp_path / "f" / "frontier.md").read_text().splitlines()) == 2 + 2
    with pytest.raises(SystemExit) as done:
        main(["sae", "frontier", str(tmp_path), "--out", str(tmp_path / "g")])
    err = capsys.readouterr().err.strip()
    assert done.value.code == 2 and len(err.splitlines()) == 1 and "sweep.json is missing; expected a finished" in err


def test_goal_needs_every_criterion():
    good = {"l0": 32.0, "explained_variance": 0.996, "recovered_vs_mean": 0.95, "dead_fraction": 0.05}
    assert meets_goal(good, 0.994)
    for key, bad in (
        ("l0", 33.0),
        ("explained_variance", 0.89),
        ("recovered_vs_mean", 0.89),
        ("dead_fraction", 0.11),
        ("recovered_vs_mean", None),
    ):
        assert not meets_goal({**good, key: bad}, 0.8), key
    assert not meets_goal(good, 0.997) and not meets_goal(good, None)  # must beat PCA-32
    assert GOAL["beat_pca_k"] == 32


def test_sweep_scores_action_fidelity_per_point(tmp_path, vla_adapter, demos_dir, make_store, make_codes, monkeypatch):
    """With a FidelitySpec each point gets the fraction of the ablation gaps it recovers."""
    from sae import sweep as sweep_module
    from sae.metrics import FidelityProbe
    from sae.sweep import FidelitySpec

    probe_frames = []

    def probe(spec, store):
        from interp.activations import demo_frames

        frames = list(demo_frames(spec.demos, stride=spec.stride))[: spec.frames]
        probe_frames.append(len(frames))
        return FidelityProbe(vla_adapter, frames, 1, "instruction")

    monkeypatch.setattr(sweep_module, "fidelity_probe", probe)
    monkeypatch.setattr(sweep_module, "fidelity_inputs", lambda spec: {"demos": spec.demos, "frames": spec.frames})
    from sae_lens import TopKTrainingSAE, TopKTrainingSAEConfig

    base = tmp_path / "base"
    TopKTrainingSAE(TopKTrainingSAEConfig(d_in=32, d_sae=64, k=8)).save_inference_model(base)
    store = make_store(tmp_path / "acts.h5", make_codes(256, seed=7))
    spec = FidelitySpec("unused", str(demos_dir), frames=4, stride=1)
    result = run_sweep(base, store, tmp_path / "sw", SweepConfig(**GRID, fidelity=spec), eval_acts=store, quiet=True)
    row = result.rows[0]
    assert probe_frames == [4] and row["recovered_vs_mean"] is not None and row["recovered_vs_zero"] is not None
    point = json.loads((tmp_path / "sw" / "points" / row["name"] / "result.json").read_text())
    assert point["action_fidelity"]["frames"] == 4 and set(point["action_fidelity"]["conditions"]) == {
        "sae",
        "zero",
        "mean",
    }


def test_cli_sweep_modes_and_ks(tmp_path, other_bases, vla_store, cli):
    sweep = (
        "sae",
        "sweep",
        "--sae",
        other_bases / "topk",
        "--acts",
        vla_store,
        "--eval-acts",
        vla_store,
        "--lrs",
        "1e-3",
        "--norms",
        "none",
        "--batch-size",
        "512",
        "--quiet",
    )
    code, out, _ = cli(*sweep, "--out", str(tmp_path / "sw"), "--modes", "scratch", "--ks", "2")
    assert code == 0 and "1 points run" in out and "frontier.md" in out
    assert (tmp_path / "sw" / "points" / "lr0.001_k2_none_scratch" / "result.json").is_file()
    code, _, err = cli(*sweep, "--out", str(tmp_path / "bad"), "--modes", "decoder")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "unknown fine-tuning mode 'decoder'" in err
    code, _, err = cli(*sweep, "--out", str(tmp_path / "bad"), "--model", "tiny-vla-default")
    assert code == 2 and "action fidelity needs both --model and --demos" in err
    assert not (tmp_path / "bad").exists()
