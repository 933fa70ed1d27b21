"""`sae sweep` resumes only points made from the same base SAE and stores (by digest), and says
when it scores on the training store."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from sae.finetune import FinetuneConfig
from sae.sweep import TRAINING_STORE, SweepConfig, run_sweep
from vla_steer.errors import VlaSteerError

ONE_POINT = SweepConfig(
    lrs=(1e-3,), l1s=(3e-5,), normalizations=("none",), base=FinetuneConfig(epochs=1, batch_size=512, log_every=2)
)


def test_resume_refuses_another_store_or_base_sae(tmp_path, base_sae_dir, vla_store, vla_data, make_store):
    out = tmp_path / "sweep"
    first = run_sweep(base_sae_dir, vla_store, out, ONE_POINT, quiet=True)
    again = run_sweep(base_sae_dir, vla_store, out, ONE_POINT, quiet=True)  # same inputs: skipped
    assert first.ran and not again.ran and again.skipped == first.ran
    other_store = make_store(tmp_path / "other.h5", (vla_data * 0.5).astype(np.float32), model="tiny-vla")
    with pytest.raises(VlaSteerError, match=r"other inputs: inputs\.store\.(store_id|sample_sha256) was"):
        run_sweep(base_sae_dir, other_store, out, ONE_POINT, quiet=True)

    assert first.scored_on == TRAINING_STORE
    (point,) = (out / "points").glob("*/result.json")
    record = json.loads(point.read_text())
    assert record["scored_on"] == TRAINING_STORE and record["inputs"]["eval_store"] == "training store"
    assert len(record["inputs"]["base_sae"]["weights_sha256"]) == 64 and record["inputs"]["store"]["sample_sha256"]
    assert json.loads((out / "sweep.json").read_text())["scored_on"] == TRAINING_STORE

    from safetensors.numpy import load_file, save_file

    other_sae = tmp_path / "other_sae"
    shutil.copytree(base_sae_dir, other_sae)
    weights = other_sae / "sae_weights.safetensors"
    tensors = load_file(weights)
    name = sorted(tensors)[0]
    tensors[name] = tensors[name] + np.float32(0.01)
    save_file(tensors, weights)
    with pytest.raises(VlaSteerError, match=r"inputs\.base_sae\.weights_sha256 was"):
        run_sweep(other_sae, vla_store, out, ONE_POINT, quiet=True)

    held_out = run_sweep(base_sae_dir, vla_store, tmp_path / "held", ONE_POINT, quiet=True, eval_acts=other_store)
    assert held_out.scored_on.startswith("held-out store")
    with pytest.raises(VlaSteerError, match=r"inputs\.eval_store"):  # scored elsewhere before
        run_sweep(base_sae_dir, vla_store, tmp_path / "held", ONE_POINT, quiet=True)


def test_cli_warns_when_scoring_on_the_training_store(tmp_path, base_sae_dir, vla_store, capsys):
    from steering.cli import main

    args = [
        "sae",
        "sweep",
        "--sae",
        str(base_sae_dir),
        "--acts",
        str(vla_store),
        "--out",
        str(tmp_path / "sw"),
        "--lrs",
        "1e-3",
        "--l1s",
        "3e-5",
        "--norms",
        "none",
        "--batch-size",
        "512",
        "--quiet",
    ]
    with pytest.raises(SystemExit) as done:
        main(args)
    assert done.value.code in (0, None)
    out, err = capsys.readouterr()
    assert "warning: no --eval-acts" in err and "training store" in err
    assert "scored on the training store" in out
