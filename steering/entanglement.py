"""Entanglement of concept directions: E(u, v) = |cos(u, v)|, with error bars and nulls.

A concept's direction comes from a contrast (task A vs task B) by a method (residual mean
difference, PCA, SAE latent difference, SAE decoded feature, token cluster). Because a direction is
a statistic of episodes, its uncertainty is estimated by resampling episodes within each task and
recomputing it (the paper reported none). Two nulls say how large |cos| is by chance: random
directions of the same space, and directions recomputed after shuffling the task labels.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from steering.errors import VlaSteerError

DirectionFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class EntanglementError(VlaSteerError):
    """Directions that cannot be compared (different widths, unknown concept or method)."""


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
    a: np.ndarray            # [n_a, d]
    b: np.ndarray            # [n_b, d]
    direction_fn: DirectionFn = mean_difference
    fixed: np.ndarray | None = None   # a direction with no sampling uncertainty (a token cluster)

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
        return self.direction_fn(pooled[order[:len(self.a)]], pooled[order[len(self.a):]])


def entanglement(u: Contrast, v: Contrast, bootstrap: int = 1000, seed: int = 0,
                 null_samples: int = 1000, level: float = 0.95) -> dict:
    """E(u, v) with a bootstrap interval and both nulls (their mean and 95th percentile)."""
    du, dv = u.direction(), v.direction()
    # The directions' width, not the samples': a decoded SAE feature maps latents to the residual.
    width = int(du.shape[-1])
    if dv.shape[-1] != width:
        raise EntanglementError(f"cannot compare {u.concept!r} (width {width}) with {v.concept!r} "
                                f"(width {dv.shape[-1]}): directions must live in the same space")
    rng = np.random.default_rng(seed)
    point = abs_cos(du, dv)
    boot = np.array([abs_cos(u.resampled(rng), v.resampled(rng)) for _ in range(bootstrap)])
    tail = (1 - level) / 2
    random_null = random_direction_null(width, null_samples, rng)
    shuffled = None
    if not (u.label_invariant or v.label_invariant):
        null = np.array([abs_cos(u.label_shuffled(rng), v.label_shuffled(rng)) for _ in range(null_samples)])
        shuffled = _null_summary(null, point)
    return {
        "pair": [u.concept, v.concept], "E": point,
        "ci95": [float(np.quantile(boot, tail)), float(np.quantile(boot, 1 - tail))] if bootstrap else None,
        "null_random": _null_summary(random_null, point),
        "null_shuffled_labels": shuffled,                 # None: not defined for label-invariant methods
        "width": width, "bootstrap": bootstrap,
    }


def random_direction_null(width: int, samples: int, rng: np.random.Generator) -> np.ndarray:
    """|cos| between independent isotropic directions in `width` dimensions."""
    x, y = rng.normal(size=(samples, width)), rng.normal(size=(samples, width))
    return np.abs((x * y).sum(axis=1)) / (np.linalg.norm(x, axis=1) * np.linalg.norm(y, axis=1))


def _null_summary(null: np.ndarray, point: float) -> dict:
    return {"mean": float(null.mean()), "p95": float(np.quantile(null, 0.95)),
            "p_value": float((1 + (null >= point).sum()) / (1 + len(null)))}


def plot_entanglement(scores: list[dict], out, title: str = "Entanglement |cos| by method"):
    """Grouped bars per concept pair and method, values written above, intervals and nulls drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from steering.files import atomic_path

    pairs = sorted({" / ".join(s["pair"]) for s in scores})
    methods = sorted({s["method"] for s in scores})
    width = 0.8 / max(1, len(methods))
    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(pairs) * max(1, len(methods)) / 2), 4), dpi=120)
    for m, method in enumerate(methods):
        for p, pair in enumerate(pairs):
            match = [s for s in scores if s["method"] == method and " / ".join(s["pair"]) == pair]
            if not match:
                continue
            s = match[0]
            x = p + (m - (len(methods) - 1) / 2) * width
            err = None
            if s.get("ci95"):
                err = [[s["E"] - s["ci95"][0]], [s["ci95"][1] - s["E"]]]
            ax.bar(x, s["E"], width * 0.9, yerr=err, capsize=3, color=f"C{m}", label=method if p == 0 else None)
            null = s["null_shuffled_labels"] or s["null_random"]
            ax.hlines(null["p95"], x - width / 2, x + width / 2, colors="k", linestyles=":")
            ax.text(x, s["E"] + 0.02, f"{s['E']:.2f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(len(pairs)), pairs)
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("E = |cos(u, v)|\n(dotted: 95th pct of the shuffled-label null;\nrandom-direction null for PCA and clusters)")
    ax.set_title(title)
    ax.legend(frameon=False, fontsize=8)
    fig.tight_layout()
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return out


def entanglement_table(files: Sequence[Path | str], pairs: Sequence[tuple[str, str]], out: Path | str,
                       bootstrap: int = 1000, seed: int = 0, null_samples: int = 1000) -> dict:
    """`vla-steer entanglement`: every pair x every method both concepts have; scores.json + figures."""
    from steering.files import provenance, write_json_atomic
    from steering.vectors import load_vectors

    concepts = {}
    for path in files:
        vectors = load_vectors(path)
        concepts[vectors.concept] = vectors
    scores = []
    for u_name, v_name in pairs:
        for name in (u_name, v_name):
            if name not in concepts:
                raise EntanglementError(f"no vectors for concept {name!r}; the files hold {sorted(concepts)}")
        u, v = concepts[u_name], concepts[v_name]
        for method in sorted(set(u.methods) & set(v.methods)):
            result = entanglement(u.methods[method].contrast(u_name, method), v.methods[method].contrast(v_name, method),
                                  bootstrap, seed, null_samples)
            scores.append({"method": method, "space": u.methods[method].space, **result})
    out = Path(out)
    table = {"scores": scores, "provenance": provenance(list(files), bootstrap=bootstrap, seed=seed)}
    write_json_atomic(out / "scores.json", table)
    for space in sorted({s["space"] for s in scores}):
        subset = [s for s in scores if s["space"] == space]
        plot_entanglement(subset, out / f"entanglement_{space}.png", f"Entanglement |cos| ({space} space)")
    (out / "scores.md").write_text(format_scores(scores))
    return table


def format_scores(scores: list[dict]) -> str:
    lines = ["| pair | method | space | E | 95% CI | random null p95 | p | shuffled-label null p95 | p |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s in scores:
        ci = s["ci95"] or [float("nan")] * 2
        rand, shuf = s["null_random"], s["null_shuffled_labels"]
        shuffled = f"{shuf['p95']:.3f} | {shuf['p_value']:.3f}" if shuf else "n/a | n/a"
        lines.append(f"| {s['pair'][0]} / {s['pair'][1]} | {s['method']} | {s['space']} | {s['E']:.3f} | "
                     f"[{ci[0]:.3f}, {ci[1]:.3f}] | {rand['p95']:.3f} | {rand['p_value']:.3f} | {shuffled} |")
    return "\n".join(lines) + "\n"
