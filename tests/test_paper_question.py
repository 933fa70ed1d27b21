"""The paper-question pipeline end to end at micro sizes (``SIZE=micro
benchmarks/paper_question/build.sh tiny-vla-default``): derivation demos in, SAEs, directions,
the pre-registered comparison, the prompt run and the findings page out. Its numbers mean nothing;
what is checked is that every step runs and hands the next what it needs, read back with other
libraries than the ones that wrote it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml
from safetensors.numpy import load_file

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
DERIVATION = {
    "close_drawer": ("default", "quickly", "slowly"),
    "stove_off": ("default", "quickly", "slowly"),
    "bowl_front_of_plate": ("default", "quickly", "slowly", "high"),
}


def _collect_derivation_demos(out: Path) -> None:
    out.mkdir()
    for task, styles in DERIVATION.items():
        for style in styles:
            subprocess.run(
                [BIN / "vla-steer", "collect", "--task", task, "--style", "" if style == "default" else style,
                 "--episodes", "1", "--seed", "100", "--image-size", "64", "--quiet",
                 "--out", out / f"{task}_{style}.hdf5"],
                check=True, capture_output=True,
            )  # fmt: skip


@pytest.fixture(scope="module")
def micro_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("paper_question")
    _collect_derivation_demos(root / "demos")
    env = os.environ | {
        "SIZE": "micro",
        "SAE_SEEDS": "0",
        "DEMOS": str(root / "demos"),
        "VLA_STEER": str(BIN / "vla-steer"),
        "PYTHON": sys.executable,
    }
    done = subprocess.run(
        ["bash", "benchmarks/paper_question/build.sh", "tiny-vla-default", str(root / "study")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    return root / "study"


def _points(spec: dict) -> int:
    """Steered points the spec declares: one per alpha of each condition (unsteered: one)."""
    return sum(len(c["alpha"]) if isinstance(c.get("alpha"), list) else 1 for c in spec["conditions"])


def test_the_comparison_runs_every_declared_point_on_every_task(micro_study: Path) -> None:
    spec = yaml.safe_load((micro_study / "comparison.yaml").read_text())
    episodes = [json.loads(line) for line in (micro_study / "comparison" / "episodes.jsonl").read_text().splitlines()]
    assert len(episodes) == _points(spec) * len(spec["tasks"]) * spec["episodes"]
    names = {c["name"] for c in spec["conditions"]}
    assert {"residual", "sae_encoder", "sae_full", "sae_scratch", "probe", "cluster"} <= names
    assert {e["condition_name"] for e in episodes} == names
    assert {e["task"] for e in episodes} == set(spec["tasks"])


def test_the_saes_are_saelens_directories_of_the_micro_size(micro_study: Path) -> None:
    with h5py.File(micro_study / "acts" / "vla.h5") as store:
        d_in = store["activations"].shape[1]
    for mode in ("base", "encoder", "full", "scratch"):
        folder = micro_study / "saes" / f"{mode}_s0"
        cfg = json.loads((folder / "cfg.json").read_text())
        weights = load_file(str(folder / "sae_weights.safetensors"))
        assert weights["W_dec"].shape == (64, d_in) == (cfg["d_sae"], cfg["d_in"])
    # the paper's mode keeps the pretrained decoder (to float rounding: saving folds its rows' norms in)
    base, encoder = (
        load_file(str(micro_study / "saes" / f"{m}_s0" / "sae_weights.safetensors")) for m in ("base", "encoder")
    )
    assert np.allclose(base["W_dec"], encoder["W_dec"], rtol=0, atol=1e-6)
    assert not np.allclose(base["W_enc"], encoder["W_enc"], rtol=0, atol=1e-6)


def test_the_page_has_the_study_and_the_prompt_reference(micro_study: Path) -> None:
    page = (micro_study / "findings.md").read_text()
    assert "## tiny-vla-default" in page
    for method in ("residual", "sae_encoder", "cluster", "prompt: quickly"):
        assert f"| {method} |" in page
    assert (micro_study / "prompt" / "summary.json").exists()
