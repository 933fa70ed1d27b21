"""Vectors files round-trip through safetensors, and the entanglement table reads them."""

import json

import numpy as np
import pytest
from safetensors import safe_open

from steering.directions import abs_cos
from steering.entanglement import entanglement_table
from steering.vectors import (
    ConceptVectors,
    MethodVectors,
    VectorsError,
    add_top_k_decoded,
    load_vectors,
    save_vectors,
)


def synthetic(concept, direction, rng, n=20):
    a = rng.normal(size=(n, len(direction))) + direction / 2
    b = rng.normal(size=(n, len(direction))) - direction / 2
    cv = ConceptVectors(concept, 3, metadata={"positive_task": concept})
    cv.methods["residual"] = MethodVectors(a.mean(0) - b.mean(0), "residual", a, b)
    cv.methods["cluster"] = MethodVectors(direction.copy(), "residual")
    return cv


def test_round_trip_and_read_back_with_safetensors(tmp_path):
    rng = np.random.default_rng(0)
    cv = synthetic("open", np.eye(8)[0] * 3, rng)
    path = save_vectors(cv, tmp_path / "open.safetensors", {"seed": 0})
    with safe_open(str(path), framework="numpy") as f:
        assert json.loads(f.metadata()["methods"])["residual"] == {"space": "residual", "width": 8}
        np.testing.assert_allclose(f.get_tensor("residual/samples_a"), cv.methods["residual"].samples_a, rtol=1e-6)
    back = load_vectors(path)
    assert back.concept == "open" and back.layer == 3
    np.testing.assert_allclose(back.methods["residual"].direction, cv.methods["residual"].direction, rtol=1e-6)
    assert back.methods["cluster"].samples_a is None


def test_entanglement_table_over_files(tmp_path):
    rng = np.random.default_rng(1)
    shared = np.eye(8)[0] * 3
    save_vectors(synthetic("open", shared, rng), tmp_path / "v" / "open.safetensors")
    save_vectors(synthetic("front", shared + np.eye(8)[1] * 3, rng), tmp_path / "v" / "front.safetensors")
    files = sorted((tmp_path / "v").glob("*.safetensors"))
    table = entanglement_table(files, [("open", "front")], tmp_path / "out", bootstrap=100, null_samples=100)
    by_method = {s["method"]: s for s in table["scores"]}
    assert set(by_method) == {"residual", "cluster"}
    assert by_method["cluster"]["E"] == pytest.approx(abs_cos(shared, shared + np.eye(8)[1] * 3))
    assert by_method["cluster"]["ci95"][0] == by_method["cluster"]["ci95"][1]  # a fixed direction
    assert (tmp_path / "out" / "scores.json").exists() and (tmp_path / "out" / "entanglement_residual.png").exists()
    with pytest.raises(Exception, match="no vectors for concept 'up'"):
        entanglement_table(files, [("open", "up")], tmp_path / "out2", bootstrap=10, null_samples=10)


def test_a_file_that_is_not_a_vectors_file(tmp_path):
    bad = tmp_path / "x.safetensors"
    bad.write_text("nope")
    with pytest.raises(VectorsError, match="x.safetensors"):
        load_vectors(bad)


def test_top_k_decoded_features_are_the_k_largest_latent_differences_rows_added(tmp_path):
    """sae:<name>:dec_top<k>: the decoder rows of the k features with the largest |mean latent
    difference|, each signed by its difference, summed; kept through a save and load, and the
    bootstrap recomputes it with the same k."""
    rng = np.random.default_rng(1)
    w_dec = rng.normal(size=(12, 6))
    za, zb = rng.random((9, 12)), rng.random((7, 12))
    za[:, 4] += 2.0  # the largest difference, positive
    zb[:, 9] += 1.5  # the second, negative
    za[:, 2] += 1.0  # the third
    cv = ConceptVectors("faster", 1)
    cv.methods["sae:s:dec"] = MethodVectors(w_dec[4].copy(), "residual", za, zb, w_dec)
    cv.methods["residual"] = MethodVectors(np.ones(6), "residual")
    assert add_top_k_decoded(cv, 3) == ["sae:s:dec_top3"]
    np.testing.assert_allclose(cv.methods["sae:s:dec_top3"].direction, w_dec[4] - w_dec[9] + w_dec[2])
    back = load_vectors(save_vectors(cv, tmp_path / "f.safetensors"))
    top3 = back.methods["sae:s:dec_top3"]
    assert top3.top_k == 3 and back.methods["sae:s:dec"].top_k == 1
    np.testing.assert_allclose(
        top3.contrast("faster", "sae:s:dec_top3").direction_fn(za, zb), w_dec[4] - w_dec[9] + w_dec[2], rtol=1e-5
    )  # float32 on disk
    with pytest.raises(VectorsError, match="k is 1; expected 2 or more"):
        add_top_k_decoded(cv, 1)
