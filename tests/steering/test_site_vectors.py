"""`vla-steer site-vectors --sae`: the SAE's latent mean difference at the site, its features ranked
by it (the contrastive choice of a feature to steer), and the refusal of an SAE trained elsewhere."""

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from interp.models import checkpoint_path
from rollouts.collect import CollectJob, collect
from steering.cli import app
from steering.vectors import load_vectors, top_features

SHIPPED_SAE = checkpoint_path().parent / "tiny-vla-default-saes" / "l2-instruction-topk32"


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("site_demos")
    return {
        style or "default": collect(
            CollectJob("stove_on", style, 1, 3, root / f"{style or 'default'}.hdf5", image_size=64)
        )
        for style in ("", "quickly")
    }


def _site_vectors(demos: dict[str, Path], out: Path, layer: int):
    return CliRunner().invoke(
        app,
        [
            "site-vectors",
            "tiny-vla-default",
            "--concept",
            "faster",
            "--layer",
            str(layer),
            "--positions",
            "instruction",
            "--stride",
            "8",
            "--a",
            str(demos["quickly"]),
            "--b",
            str(demos["default"]),
            "--sae",
            str(SHIPPED_SAE),
            "--out",
            str(out),
            "--quiet",
        ],
    )


def test_the_sae_latent_difference_and_its_top_features(demos, tmp_path):
    result = _site_vectors(demos, tmp_path / "faster.safetensors", layer=2)
    assert result.exit_code == 0, result.output
    vectors = load_vectors(tmp_path / "faster.safetensors")
    latent = vectors.methods["sae:l2-instruction-topk32"]
    assert latent.space == "latent" and latent.direction.shape == (256,)
    # the latent difference is the difference of the per-episode latent means it was made from
    assert np.allclose(latent.direction, latent.samples_a.mean(0) - latent.samples_b.mean(0), atol=1e-5)
    ranked = top_features(latent)
    assert [i for i, _ in ranked] == list(np.argsort(-np.abs(latent.direction))[:5])
    assert vectors.metadata["sae:l2-instruction-topk32:top_feature"] == ranked[0][0]
    assert f"top features by mean difference {ranked[0][0]} (" in result.output


def test_an_sae_trained_at_another_layer_is_refused(demos, tmp_path):
    result = _site_vectors(demos, tmp_path / "x.safetensors", layer=1)
    assert result.exit_code != 0
    message = str(result.exception) if result.exception else result.output
    assert "trained at layer 2" in message and "expected --layer 1" in message
    assert not (tmp_path / "x.safetensors").exists()


def _prompt_contrast(demos, out: Path, a_style: str, b_style: str):
    return CliRunner().invoke(
        app,
        [
            "site-vectors",
            "tiny-vla-default",
            "--concept",
            "faster",
            "--layer",
            "0",
            "--positions",
            "state",
            "--stride",
            "8",
            "--a",
            str(demos["default"]),
            "--a-style",
            a_style,
            "--b-style",
            b_style,
            "--out",
            str(out),
            "--quiet",
        ],
    )


def test_a_prompt_contrast_differs_only_by_the_instruction(demos, tmp_path):
    same = _prompt_contrast(demos, tmp_path / "same.safetensors", "default", "default")
    assert same.exit_code == 0, same.output
    assert not np.any(load_vectors(tmp_path / "same.safetensors").methods["residual"].direction)  # identical inputs
    styled = _prompt_contrast(demos, tmp_path / "styled.safetensors", "quickly", "default")
    assert styled.exit_code == 0, styled.output
    vectors = load_vectors(tmp_path / "styled.safetensors")
    residual = vectors.methods["residual"]
    assert vectors.metadata["contrast"] == "prompt" and np.linalg.norm(residual.direction) > 0.1
    assert len(residual.samples_a) == len(residual.samples_b)  # the same episodes on both sides
    one = CliRunner().invoke(
        app,
        [
            "site-vectors",
            "tiny-vla-default",
            "--concept",
            "x",
            "--layer",
            "0",
            "--a",
            str(demos["default"]),
            "--a-style",
            "quickly",
            "--out",
            str(tmp_path / "one.safetensors"),
        ],
    )
    assert one.exit_code != 0 and "give both --a-style and --b-style" in str(one.exception)
