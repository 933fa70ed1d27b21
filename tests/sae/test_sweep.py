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
    config = SweepConfig(lrs=(1e-4, 1e-3), l1s=(3e-5,), normalizations=("none", "expected_average"),
                         base=FinetuneConfig(epochs=1, batch_size=256, log_every=2))
    out = tmp_path / "sweep"
    first = run_sweep(base_sae_dir, vla_store, out, config, quiet=True)
    assert len(first.ran) == 4 and not first.skipped
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["name"] for r in rows] == ["lr0.0001_l13e-05_none", "lr0.001_l13e-05_none",
                                         "lr0.0001_l13e-05_expected_average", "lr0.001_l13e-05_expected_average"]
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
            assert path.stat().st_mtime_ns == mtime      # finished points were not rerun
    assert again.rows[1] == first.rows[1]


def test_sae_cli_pretrain_finetune_eval_sweep(tmp_path, base_store, vla_store, capsys):
    from sae_lens import SAE

    from steering.cli import main

    def cli(*args: str) -> int:
        try:
            main(list(args))
        except SystemExit as done:
            return int(done.code or 0)
        return 0

    base, ft = tmp_path / "saes" / "base", tmp_path / "saes" / "ft"
    assert cli("sae", "pretrain", "--acts", str(base_store), "--d-sae", "64", "--out", str(base), "--epochs", "1",
               "--l1", "1", "--lr", "3e-3") == 0
    assert cli("sae", "finetune", "--sae", str(base), "--acts", str(vla_store), "--out", str(ft), "--epochs", "1",
               "--quiet") == 0
    assert SAE.load_from_disk(ft).cfg.d_sae == 64 and "after 16 steps" in capsys.readouterr().out
    assert cli("sae", "eval", "--sae", str(ft), "--acts", str(vla_store), "--no-pca") == 0
    assert "explained_variance" in json.loads((ft / "eval.json").read_text())["metrics"]
    assert cli("sae", "sweep", "--sae", str(base), "--acts", str(vla_store), "--out", str(tmp_path / "sw"),
               "--lrs", "1e-3", "--l1s", "3e-5", "--norms", "l2", "--batch-size", "512", "--quiet") == 0
    assert "1 points run" in capsys.readouterr().out
    capsys.readouterr()
    assert cli("sae", "finetune", "--sae", str(tmp_path), "--acts", str(vla_store), "--out", str(ft)) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "cfg.json is missing" in err and len(err.splitlines()) == 1
