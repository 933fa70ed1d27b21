"""The lr x L1 x normalisation sweep: tables, figures, resumability; and the `sae` CLI chain."""

from __future__ import annotations

import csv
import json

import pytest

from sae.finetune import FinetuneConfig
from sae.sweep import SweepConfig, pareto_front, run_sweep

PNG = b"\x89PNG\r\n\x1a\n"


def test_pareto_front():
    points = [(10, 1.0), (5, 2.0), (12, 3.0), (5, 1.5), (20, 0.5)]
    assert pareto_front(points) == [True, False, False, True, True]


def test_sweep_writes_tables_and_figures_and_skips_finished_points(tmp_path, base_sae_dir, vla_store):
    config = SweepConfig(
        lrs=(1e-4, 1e-3),
        l1s=(3e-5,),
        normalizations=("none", "expected_average"),
        base=FinetuneConfig(epochs=1, batch_size=256, log_every=2),
    )
    out = tmp_path / "sweep"
    first = run_sweep(base_sae_dir, vla_store, out, config, quiet=True)
    assert len(first.ran) == 4 and not first.skipped
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["name"] for r in rows] == [
        "lr0.0001_l13e-05_none",
        "lr0.001_l13e-05_none",
        "lr0.0001_l13e-05_expected_average",
        "lr0.001_l13e-05_expected_average",
    ]
    point = json.loads((out / "points" / rows[1]["name"] / "result.json").read_text())
    assert float(rows[1]["mse"]) == pytest.approx(point["metrics"]["mse"])
    assert point["history"][-1]["step"] == 8 and point["config"]["lr"] == 1e-3
    md = (out / "results.md").read_text().splitlines()
    assert md[0].startswith("| lr | l1 | normalization | mse") and len(md) == 2 + 4
    assert any(r["pareto"] == "True" for r in rows)
    for name in ("loss_curves.png", "frontier.png"):
        assert (out / name).read_bytes()[:8] == PNG
    assert not any((out / "points").glob("*/checkpoints"))

    stamp = {p: p.stat().st_mtime_ns for p in (out / "points").glob("*/result.json")}
    (out / "points" / rows[0]["name"] / "result.json").unlink()
    again = run_sweep(base_sae_dir, vla_store, out, config, quiet=True)
    assert again.ran == [rows[0]["name"]] and len(again.skipped) == 3
    for path, mtime in stamp.items():
        if rows[0]["name"] not in str(path):
            assert path.stat().st_mtime_ns == mtime  # finished points were not rerun
    assert again.rows[1] == first.rows[1]


def test_sae_cli_pretrain_finetune_eval_sweep(tmp_path, base_store, vla_store, cli):
    from sae_lens import SAE

    base, ft = tmp_path / "saes" / "base", tmp_path / "saes" / "ft"
    pretrained = cli(
        "sae",
        "pretrain",
        "--acts",
        base_store,
        "--d-sae",
        "64",
        "--out",
        base,
        "--epochs",
        "1",
        "--l1",
        "1",
        "--lr",
        "3e-3",
    )
    tuned = cli("sae", "finetune", "--sae", base, "--acts", vla_store, "--out", ft, "--epochs", "1", "--quiet")
    assert pretrained.code == tuned.code == 0
    assert SAE.load_from_disk(ft).cfg.d_sae == 64 and "after 16 steps" in pretrained.out + tuned.out
    assert cli("sae", "eval", "--sae", ft, "--acts", vla_store, "--no-pca").code == 0
    assert "explained_variance" in json.loads((ft / "eval.json").read_text())["metrics"]
    swept = cli(
        "sae",
        "sweep",
        "--sae",
        base,
        "--acts",
        vla_store,
        "--out",
        tmp_path / "sw",
        "--lrs",
        "1e-3",
        "--l1s",
        "3e-5",
        "--norms",
        "l2",
        "--batch-size",
        "512",
        "--quiet",
    )
    assert swept.code == 0 and "1 points run" in swept.out
    code, _, err = cli("sae", "finetune", "--sae", tmp_path, "--acts", vla_store, "--out", ft)
    err = err.strip()
    assert code == 2 and err.startswith("error: ") and "cfg.json is missing" in err and len(err.splitlines()) == 1


def test_the_l1_axis_is_the_base_architectures_own_coefficient(tmp_path, other_bases, vla_store, capsys):
    """TopK: no L1 axis (explicit values refused, exit 2); JumpReLU: the values are its
    l0_coefficient and must be given; nothing is run or written when refused."""
    from steering.cli import main
    from vla_steer.errors import ModelError

    grid = dict(lrs=(1e-3,), normalizations=("none",), base=FinetuneConfig(epochs=1, batch_size=512, log_every=1))
    topk = run_sweep(other_bases / "topk", vla_store, tmp_path / "topk", SweepConfig(**grid), quiet=True)
    assert topk.ran == ["lr0.001_none"] and topk.rows[0]["l1"] is None
    assert "| 0.001 | - | none |" in (tmp_path / "topk" / "results.md").read_text()
    with pytest.raises(ModelError, match="no sparsity coefficient"):
        run_sweep(other_bases / "topk", vla_store, tmp_path / "topk2", SweepConfig(**grid, l1s=(1e-4,)), quiet=True)
    with pytest.raises(ModelError, match=r"jumprelu SAE: the sweep's L1 axis sets its l0_coefficient.*--l1s"):
        run_sweep(other_bases / "jumprelu", vla_store, tmp_path / "jr", SweepConfig(**grid), quiet=True)
    assert not (tmp_path / "topk2").exists() and not (tmp_path / "jr").exists()
    jumprelu = run_sweep(
        other_bases / "jumprelu", vla_store, tmp_path / "jr", SweepConfig(**grid, l1s=(0.5,)), quiet=True
    )
    point = json.loads((tmp_path / "jr" / "points" / "lr0.001_l00.5_none" / "result.json").read_text())
    assert jumprelu.ran == ["lr0.001_l00.5_none"]
    assert point["sparsity_coefficient"]["field"] == "l0_coefficient" and point["sparsity_coefficient"]["value"] == 0.5
    capsys.readouterr()
    with pytest.raises(SystemExit) as done:
        main(
            [
                "sae",
                "sweep",
                "--sae",
                str(other_bases / "topk"),
                "--acts",
                str(vla_store),
                "--eval-acts",
                str(vla_store),
                "--out",
                str(tmp_path / "cli"),
                "--lrs",
                "1e-3",
                "--l1s",
                "1e-5,1e-4",
                "--norms",
                "none",
                "--quiet",
            ]
        )
    err = capsys.readouterr().err.strip()
    assert (
        done.value.code == 2
        and len(err.splitlines()) == 1
        and "topk SAE" in err
        and "--l1s 1e-05 would be ignored" in err
    )
    assert not (tmp_path / "cli").exists()
