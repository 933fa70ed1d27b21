"""Concept directions from contrast samples: the math that vectors and entanglement share.

A contrast holds one concept's per-episode samples of its two tasks (activations or SAE latents);
a direction function turns them into one vector: the mean difference (contrastive activation
addition), the pooled first principal component signed toward A, or the decoder rows of the
SAE features whose activation differs most.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

DirectionFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def mean_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Contrastive activation addition: mu_A - mu_B."""
    return a.mean(axis=0) - b.mean(axis=0)


def first_principal_component(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Top PC of the pooled contrast samples, signed to point from B toward A."""
    pooled = np.concatenate([a, b])
    centred = pooled - pooled.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    pc = vt[0]
    return pc if pc @ mean_difference(a, b) >= 0 else -pc


def decoded_top_feature(w_dec: np.ndarray, k: int = 1) -> DirectionFn:
    """SAE latents in, the decoder rows of the top-|delta z| feature(s) out (signed by delta z)."""

    def direction(za: np.ndarray, zb: np.ndarray) -> np.ndarray:
        delta = mean_difference(za, zb)
        top = np.argsort(-np.abs(delta))[:k]
        return (np.sign(delta[top])[:, None] * w_dec[top]).sum(axis=0)

    return direction


def abs_cos(u: np.ndarray, v: np.ndarray) -> float:
    denom = float(np.linalg.norm(u) * np.linalg.norm(v))
    return abs(float(u @ v)) / denom if denom > 0 else 0.0


@dataclass
class Contrast:
    """One concept's samples: per-episode vectors (activations or latents) of its two tasks."""

    concept: str
    a: np.ndarray  # [n_a, d]
    b: np.ndarray  # [n_b, d]
    direction_fn: DirectionFn = mean_difference
    fixed: np.ndarray | None = None  # a direction with no sampling uncertainty (a token cluster)

    @property
    def label_invariant(self) -> bool:
        """True when shuffling task labels cannot change |cos|: a fixed direction, or the pooled
        PCA (labels only choose its sign). The shuffled-label null says nothing about those."""
        return self.fixed is not None or self.direction_fn is first_principal_component

    def direction(self) -> np.ndarray:
        return self.fixed if self.fixed is not None else self.direction_fn(self.a, self.b)

    def resampled(self, rng: np.random.Generator) -> np.ndarray:
        if self.fixed is not None:
            return self.fixed
        ia = rng.integers(0, len(self.a), len(self.a))
        ib = rng.integers(0, len(self.b), len(self.b))
        return self.direction_fn(self.a[ia], self.b[ib])

    def label_shuffled(self, rng: np.random.Generator) -> np.ndarray:
        if self.fixed is not None:
            return self.fixed
        pooled = np.concatenate([self.a, self.b])
        order = rng.permutation(len(pooled))
        return self.direction_fn(pooled[order[: len(self.a)]], pooled[order[len(self.a) :]])


def random_direction(like: np.ndarray, seed: int = 0) -> np.ndarray:
    """A direction drawn uniformly on the sphere (seeded), with ``like``'s width and norm: the
    same-site, same-norm control for a steering vector."""
    like = np.asarray(like, dtype=np.float64)
    draw = np.random.default_rng(seed).standard_normal(like.shape)
    return draw / np.linalg.norm(draw) * float(np.linalg.norm(like))
