"""What `sae pretrain` and `sae sweep` print: final metrics (checked against a reconstruction computed
with sae_lens itself) and a point counter."""

from __future__ import annotations

import json

import numpy as np
import pytest


def test_pretrain_prints_and_records_its_final_metrics(tmp_path, base_store, cli):
    import h5py
    import torch
    from sae_lens import SAE

    out = tmp_path / "base"
    code, printed, _ = cli(
        "sae",
        "pretrain",
        "--acts",
        str(base_store),
        "--d-sae",
        "64",
        "--out",
        str(out),
        "--epochs",
        "1",
        "--l1",
        "1",
        "--lr",
        "3e-3",
    )
    assert code == 0
    record = json.loads((out / "training_metrics.json").read_text())
    m = record["metrics"]
    # the same numbers from the saved file, read back by sae_lens, on the store read by h5py
    with h5py.File(base_store, "r") as f:
        x = torch.from_numpy(np.asarray(f["activations"][: int(f.attrs["n_rows"])], dtype=np.float32))
    sae = SAE.load_from_disk(str(out))
    with torch.no_grad():
        z = sae.encode(x)
        x_hat = sae.decode(z)
    err = ((x - x_hat) ** 2).double()
    assert m["rows"] == len(x)
    assert m["mse"] == pytest.approx(float(err.mean()), rel=1e-4)
    centred = ((x - x.mean(0)) ** 2).double().sum()
    assert m["explained_variance"] == pytest.approx(1 - float(err.sum() / centred), abs=1e-4)
    assert m["l0"] == pytest.approx(float((z > 0).sum(-1).float().mean()), rel=1e-4)
    line = next(line for line in printed.splitlines() if line.startswith("final mse"))
    assert f"final mse {m['mse']:.4g}" in line and f"explained variance {m['explained_variance']:.3f}" in line
    assert f"L0 {m['l0']:.1f}" in line and "in-sample" in line


def test_sweep_counts_its_points(tmp_path, base_sae_dir, vla_store, cli):
    sweep = (
        "sae",
        "sweep",
        "--sae",
        base_sae_dir,
        "--acts",
        vla_store,
        "--out",
        tmp_path / "sw",
        "--lrs",
        "1e-3,3e-3",
        "--l1s",
        "3e-5",
        "--norms",
        "none",
        "--batch-size",
        "512",
    )
    code, _, err = cli(*sweep)
    assert code == 0 and "sae sweep: 100%" in err and "2/2 [" in err, err[-500:]
    assert "mse " in err and "L0 " in err  # the last finished point's numbers
    # a resume starts the counter at the finished points
    captured = cli(*sweep)
    assert captured.code == 0 and "2/2 [" in captured.err and "0 points run, 2 already done" in captured.out
    quiet = cli(*sweep, "--quiet")
    assert quiet.code == 0 and "sae sweep" not in quiet.err
