"""Entanglement: |cos| computed two ways, bootstrap coverage near nominal, nulls, width checks."""

import numpy as np
import pytest

from steering.directions import (
    Contrast,
    abs_cos,
    decoded_top_feature,
    first_principal_component,
)
from steering.entanglement import EntanglementError, entanglement, random_direction_null


def synthetic_contrast(rng, direction, n=30, noise=1.0, name="c"):
    d = len(direction)
    a = rng.normal(0, noise, size=(n, d)) + direction / 2
    b = rng.normal(0, noise, size=(n, d)) - direction / 2
    return Contrast(name, a, b)


def test_abs_cos_against_the_angle_between_vectors():
    theta = 1.1
    u, v = np.array([1.0, 0, 0]), np.array([np.cos(theta), np.sin(theta), 0])
    assert abs_cos(u, v) == pytest.approx(abs(np.cos(theta)))
    assert abs_cos(u, -v) == pytest.approx(abs(np.cos(theta)))


def test_bootstrap_interval_covers_the_true_value_at_about_the_nominal_rate():
    rng = np.random.default_rng(0)
    d, trials, covered = 8, 60, 0
    true_u = np.eye(d)[0] * 3
    true_v = (np.eye(d)[0] * np.cos(1.0) + np.eye(d)[1] * np.sin(1.0)) * 3
    truth = abs_cos(true_u, true_v)
    for t in range(trials):
        u = synthetic_contrast(rng, true_u, n=40)
        v = synthetic_contrast(rng, true_v, n=40)
        low, high = entanglement(u, v, bootstrap=300, seed=t, null_samples=10)["ci95"]
        covered += low <= truth <= high
    # Percentile bootstrap of a |cos| is slightly conservative or liberal; nominal is 95 %.
    assert 0.82 <= covered / trials <= 1.0, covered / trials


def test_nulls_separate_a_real_alignment_from_chance():
    rng = np.random.default_rng(1)
    shared = rng.normal(size=16) * 4
    u, v = synthetic_contrast(rng, shared, name="open"), synthetic_contrast(rng, shared, name="front")
    result = entanglement(u, v, bootstrap=200, null_samples=300)
    assert result["E"] > result["null_shuffled_labels"]["p95"] and result["null_shuffled_labels"]["p_value"] < 0.01
    unrelated = synthetic_contrast(rng, rng.normal(size=16) * 0.0, name="none")  # no signal at all
    chance = entanglement(u, unrelated, bootstrap=50, null_samples=300)
    assert chance["null_shuffled_labels"]["p_value"] > 0.01


def test_shuffled_label_null_is_left_out_where_labels_cannot_matter():
    """Pooled PCA is label-free up to sign and a token cluster is fixed: shuffling labels gives
    back E itself, a 'null' that would read as p ~ 0.5 whatever the truth. It is not reported."""
    rng = np.random.default_rng(4)
    u, v = synthetic_contrast(rng, rng.normal(size=8), name="u"), synthetic_contrast(rng, rng.normal(size=8), name="v")
    pca_u = Contrast("u", u.a, u.b, first_principal_component)
    pca_v = Contrast("v", v.a, v.b, first_principal_component)
    assert abs_cos(pca_u.label_shuffled(rng), pca_v.label_shuffled(rng)) == pytest.approx(
        abs_cos(pca_u.direction(), pca_v.direction())
    )
    fixed = Contrast("w", u.a, u.b, fixed=rng.normal(size=8))
    for a, b in ((pca_u, pca_v), (u, fixed)):
        result = entanglement(a, b, bootstrap=20, null_samples=50)
        assert result["null_shuffled_labels"] is None and result["null_random"]["p95"] > 0
    assert entanglement(u, v, bootstrap=20, null_samples=50)["null_shuffled_labels"] is not None


def test_random_null_lives_in_the_space_of_the_direction_not_of_the_samples():
    rng = np.random.default_rng(5)
    w_dec = rng.normal(size=(64, 8))  # 64 latents decoding into an 8-d residual
    za, zb = rng.normal(size=(20, 64)) + 1.0, rng.normal(size=(20, 64))
    u = Contrast("u", za, zb, decoded_top_feature(w_dec))
    v = Contrast("v", zb, za + 0.5, decoded_top_feature(w_dec))
    result = entanglement(u, v, bootstrap=10, null_samples=4000)
    assert result["width"] == 8
    expected_p95 = np.quantile(random_direction_null(8, 20000, np.random.default_rng(0)), 0.95)
    assert result["null_random"]["p95"] == pytest.approx(expected_p95, abs=0.03)


def test_random_direction_null_matches_its_known_mean():
    rng = np.random.default_rng(2)
    d = 64
    null = random_direction_null(d, 20000, rng)
    # E|cos| between random directions in d dims ~ sqrt(2 / (pi d)) for large d.
    assert null.mean() == pytest.approx(np.sqrt(2 / (np.pi * d)), rel=0.05)


def test_pca_direction_and_decoded_feature():
    rng = np.random.default_rng(3)
    axis = np.zeros(6)
    axis[2] = 5.0
    c = synthetic_contrast(rng, axis, noise=0.3)
    assert abs_cos(first_principal_component(c.a, c.b), axis) > 0.99
    assert first_principal_component(c.a, c.b)[2] > 0  # signed from B toward A
    w_dec = rng.normal(size=(6, 4))
    za, zb = np.zeros((5, 6)), np.zeros((5, 6))
    za[:, 4], zb[:, 4] = 2.0, 0.5  # feature 4 separates the tasks
    np.testing.assert_allclose(decoded_top_feature(w_dec)(za, zb), w_dec[4])


def test_directions_of_different_widths_are_refused():
    rng = np.random.default_rng(4)
    with pytest.raises(EntanglementError, match="width 8.*width 5"):
        entanglement(synthetic_contrast(rng, np.ones(8)), synthetic_contrast(rng, np.ones(5)))
