"""How good an SAE is on a store, a PCA baseline at matched dimension, and action fidelity.

Reconstruction metrics stream over the store in file order (never all in memory), all in the
input's space (a recorded input scale is undone by :class:`sae.io.LoadedSAE`):

``mse``                        mean over tokens and dimensions of ``(x - x_hat)^2``
``mse_per_token``              mean over tokens of ``|x - x_hat|^2`` (sae-lens's ``mse_loss``)
``explained_variance``         ``1 - E|x - x_hat|^2 / E|x - E x|^2``
``cosine``                     mean over tokens of ``cos(x, x_hat)``
``l0``                         mean number of non-zero latents per token
``dead_fraction``              latents that never fired on the evaluated rows
``dense_fraction@p``           latents firing on more than a fraction ``p`` of tokens
``shrinkage``                  mean over tokens of ``|x_hat| / |x|`` (< 1: the L1 penalty shrinks)
``relative_reconstruction_bias``  ``E|x_hat|^2 / E[x . x_hat]`` (Wright & Sharkey's gamma; 1 unbiased)

Action fidelity (the policy analogue of "CE loss recovered") splices the SAE reconstruction into
block ``layer``'s output at the chosen positions, per token, during the prefill pass, and compares
``adapter.act`` against the unmodified policy, and against zero- and mean-ablation of the same
positions.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from interp.activations import (
    ActivationStore,
    block_output_hook,
    block_residuals,
    demo_frames,
    select_positions,
)
from interp.adapters.inspect import load_adapter
from sae.io import SAEFormatError, load_sae, sae_provenance, sae_site
from vla_steer.errors import VlaSteerError, refuse_mismatch
from vla_steer.files import provenance, write_json_atomic

if TYPE_CHECKING:
    import torch

    from interp.activations import ActivationStore, Frame
    from interp.protocol import VLAAdapter
    from sae.io import LoadedSAE

DENSE_THRESHOLDS = (0.01, 0.1)


@dataclass
class _Sums:
    """Float64 running sums; the variance is centred on a reference row (the first batch's
    mean) so that large offsets do not cancel catastrophically."""

    ref: np.ndarray
    n: int = 0
    err: float = 0.0
    centred: np.ndarray | None = None
    centred_sq: float = 0.0
    cosine: float = 0.0
    l0: float = 0.0
    ratio: float = 0.0
    hat_sq: float = 0.0
    dot: float = 0.0
    fired: np.ndarray | None = None

    def add(self, x: np.ndarray, x_hat: np.ndarray, active: np.ndarray) -> None:
        c = x - self.ref
        x_norm, hat_norm = np.linalg.norm(x, axis=1), np.linalg.norm(x_hat, axis=1)
        dot = (x * x_hat).sum(axis=1)
        self.n += len(x)
        self.err += float(((x - x_hat) ** 2).sum())
        self.centred = c.sum(axis=0) + (0 if self.centred is None else self.centred)
        self.centred_sq += float((c**2).sum())
        self.cosine += float((dot / np.maximum(x_norm * hat_norm, 1e-12)).sum())
        self.ratio += float((hat_norm / np.maximum(x_norm, 1e-12)).sum())
        self.hat_sq += float((hat_norm**2).sum())
        self.dot += float(dot.sum())
        self.l0 += float(active.sum())
        self.fired = active.sum(axis=0) + (0 if self.fired is None else self.fired)

    def result(self, d: int, thresholds: Sequence[float]) -> dict[str, float]:
        total_var = self.centred_sq - float((self.centred**2).sum()) / self.n
        freq = self.fired / self.n
        out = {
            "rows": self.n,
            "mse": self.err / (self.n * d),
            "mse_per_token": self.err / self.n,
            "explained_variance": 1.0 - self.err / total_var if total_var > 0 else float("nan"),
            "cosine": self.cosine / self.n,
            "l0": self.l0 / self.n,
            "dead_fraction": float((self.fired == 0).mean()),
            "shrinkage": self.ratio / self.n,
            "relative_reconstruction_bias": self.hat_sq / self.dot if self.dot else float("nan"),
        }
        out.update({f"dense_fraction@{p:g}": float((freq > p).mean()) for p in thresholds})
        return out


def evaluate_sae(
    sae: LoadedSAE,
    store: ActivationStore,
    *,
    batch_size: int = 4096,
    max_rows: int | None = None,
    dense_thresholds: Sequence[float] = DENSE_THRESHOLDS,
    device: str = "cpu",
) -> dict[str, float]:
    """Reconstruction and sparsity metrics of ``sae`` over (the first ``max_rows`` of) ``store``."""
    import torch

    store.require_rows()
    sae.require_store_width(store)
    sums: _Sums | None = None
    sae.sae.to(device).eval()
    with torch.no_grad():
        for _, block in store.iter_chunks(read_rows=batch_size, max_rows=max_rows):
            x = block.astype(np.float32)
            x_hat, feats = sae.reconstruct(torch.from_numpy(x).to(device))
            sums = sums or _Sums(ref=x.astype(np.float64).mean(axis=0))
            sums.add(x.astype(np.float64), x_hat.double().cpu().numpy(), (feats > 0).cpu().numpy())
    return sums.result(store.d_model, dense_thresholds)


def pca_limit(d: int, rows: int) -> int:
    """The most principal components there are: ``min(width, rows)``, as in scikit-learn."""
    return max(1, min(int(d), int(rows)))


def _moments(store: ActivationStore, max_rows: int | None = None) -> tuple[int, np.ndarray, np.ndarray]:
    """Rows, mean and covariance of (the first ``max_rows`` of) ``store``, streamed in float64 and
    centred on the first chunk's mean (no catastrophic cancellation on offset residuals)."""
    d = store.d_model
    ref, n = None, 0
    s1, s2 = np.zeros(d), np.zeros((d, d))
    for _, block in store.iter_chunks(max_rows=max_rows):
        x = block.astype(np.float64)
        ref = x.mean(axis=0) if ref is None else ref
        c = x - ref
        s1 += c.sum(axis=0)
        s2 += c.T @ c
        n += len(x)
    mean_c = s1 / max(n, 1)
    return n, (0 if ref is None else ref) + mean_c, s2 / max(n, 1) - np.outer(mean_c, mean_c)


def pca_baseline(store: ActivationStore, ks: Sequence[int], *, max_rows: int | None = None) -> dict[str, Any]:
    """Fraction of the variance the top-``k`` principal components explain, for each ``k``:
    what a dense linear code of that many dimensions achieves on the same rows.

    There are at most ``max_k`` = :func:`pca_limit` (the store's width, or its rows if fewer)
    components: a larger ``k`` is reported at ``max_k`` (keyed by ``max_k``, never by the larger
    number) and listed in ``clipped`` as ``{requested: max_k}``."""
    n, _, cov = _moments(store, max_rows)
    eig = np.clip(np.linalg.eigvalsh(cov)[::-1], 0.0, None)
    cumulative = np.cumsum(eig) / eig.sum()
    limit = pca_limit(store.d_model, n)
    effective = {int(k): min(max(int(k), 1), limit) for k in ks}
    return {
        "rows": n,
        "max_k": limit,
        "explained_variance": {k: float(cumulative[k - 1]) for k in sorted(set(effective.values()))},
        "clipped": {k: e for k, e in effective.items() if e != k},
    }


def pca_heldout_curve(fit: ActivationStore, score: ActivationStore, *, max_rows: int | None = None) -> list[float]:
    """Explained variance on ``score`` of PCA fitted on ``fit`` (its mean and top-``k`` components),
    for every ``k`` = 1..d: entry ``k - 1``. The out-of-sample baseline for an SAE trained on ``fit``
    and evaluated on ``score`` (``fit`` may be ``score``: then it equals :func:`pca_baseline`)."""
    _, mean_fit, cov_fit = _moments(fit, max_rows)
    _, mean_score, cov_score = _moments(score, max_rows)
    vectors = np.linalg.eigh(cov_fit)[1][:, ::-1]
    offset = mean_score - mean_fit
    around_fit = cov_score + np.outer(offset, offset)  # E[(x - mean_fit)(x - mean_fit)^T] on score
    captured = np.cumsum(np.einsum("dk,de,ek->k", vectors, around_fit, vectors))
    total = float(np.trace(cov_score))
    return [float(1.0 - (np.trace(around_fit) - c) / total) for c in captured]


def evaluate(
    sae_dir: Path | str,
    acts: Path | str,
    *,
    out: Path | str | None = None,
    max_rows: int | None = None,
    batch_size: int = 4096,
    pca: bool = True,
    fidelity_model: Path | str | None = None,
    fidelity_demos: Path | str | None = None,
    fidelity_frames: int = 200,
    fidelity_stride: int = 5,
    trust_remote_code: bool = False,
    allow_mismatch: bool = False,
) -> dict[str, Any]:
    """``vla-steer sae eval``: metrics of an SAE directory on a store, plus the PCA baseline at the
    SAE's L0 (rounded) and at powers of two, and (given a policy and logged demos) action fidelity
    at the store's layer and positions; written as JSON to ``out`` when given. A store captured at
    another layer than the SAE's recorded ``hook_layer`` is refused unless ``allow_mismatch`` (then
    the report records it)."""
    loaded = load_sae(sae_dir)
    with ActivationStore(acts) as store:
        trained, captured = sae_site(sae_dir)["hook_layer"], store.attrs.get("layer")
        hook = str(store.attrs.get("hook", ""))
    if trained is not None and captured is not None and int(captured) != int(trained):
        refuse_mismatch(
            f"--sae {sae_dir}",
            f"hook_layer {trained} (the layer it was trained at)",
            f"--acts {acts} was captured at layer {int(captured)}",
            allow_mismatch,
        )
    policy = (
        fidelity_adapter(loaded, fidelity_model, trust_remote_code)  # fail early
        if fidelity_model is not None
        else None
    )
    if policy is not None and hook and not hook.startswith(f"{policy.group().layers_path}."):
        raise SAEFormatError(
            f"--acts {acts} was captured at {hook!r}, not in {getattr(policy, 'name', 'the policy')}'s main "
            f"stack ({policy.group().layers_path}); action fidelity splices the SAE into that stack only: "
            "evaluate this SAE without --model"
        )
    with ActivationStore(acts) as store:
        loaded.require_store_width(store)
        metrics = evaluate_sae(loaded, store, batch_size=batch_size, max_rows=max_rows)
        report: dict[str, Any] = {"sae": sae_provenance(loaded), "store": store.fingerprint(), "metrics": metrics}
        if allow_mismatch:
            report["allow_mismatch"] = True
        if pca:
            l0_k = max(1, round(metrics["l0"]))
            limit = pca_limit(store.d_model, metrics["rows"])  # PCA has no more components than this
            matched = min(l0_k, limit)
            ks = sorted({matched, *(2**i for i in range(int(np.log2(limit)) + 1))})
            base = pca_baseline(store, ks, max_rows=max_rows)
            clipped = None
            if matched < l0_k:
                why = (
                    f"the residual width d_model={store.d_model}"
                    if limit == store.d_model
                    else f"the {limit} rows evaluated"
                )
                clipped = f"the SAE's L0 ({l0_k}) exceeds {why}: PCA has {limit} components at most"
            report["pca"] = {
                **base,
                "matched_k": matched,
                "l0_k": l0_k,
                "k_clipped": clipped,
                "matched_explained_variance": base["explained_variance"][matched],
            }
        layer, positions = int(store.attrs["layer"]), str(store.attrs["positions"])
    if fidelity_model is not None and fidelity_demos is not None:
        report["action_fidelity"] = _fidelity_on_demos(
            loaded, policy, fidelity_demos, layer, positions, fidelity_frames, fidelity_stride
        )
    report["provenance"] = provenance(
        max_rows=max_rows, fidelity_model=_str_or_none(fidelity_model), fidelity_demos=_str_or_none(fidelity_demos)
    )
    if out is not None:
        write_json_atomic(out, report)
    return report


def _str_or_none(path: Path | str | None) -> str | None:
    return None if path is None else str(path)


def fidelity_adapter(sae: LoadedSAE, model: Path | str | VLAAdapter, trust_remote_code: bool = False) -> VLAAdapter:
    """The policy for action fidelity (a model directory is loaded, its own Python code built only
    with ``trust_remote_code``), checked against the SAE: its
    residual stream must be as wide as the SAE's input. SAEFormatError naming both otherwise."""
    if isinstance(model, (str, Path)):
        adapter, where = load_adapter(Path(model), trust_remote_code), str(model)
    else:
        adapter, where = model, getattr(model, "name", "the policy")
    if int(adapter.d_model) != sae.d_in:
        raise SAEFormatError(
            f"--model {where}: its residual stream is {adapter.d_model} wide but the SAE in "
            f"{sae.path or 'memory'} expects d_in={sae.d_in}; expected the model whose activations "
            "the SAE was trained on"
        )
    return adapter


def _fidelity_on_demos(
    sae: LoadedSAE,
    model: Path | str | VLAAdapter,
    demos: Path | str,
    layer: int,
    positions: str,
    frames: int,
    stride: int,
) -> dict[str, Any]:
    from itertools import islice

    adapter = fidelity_adapter(sae, model)
    if not 0 <= layer < adapter.n_layers:
        raise SAEFormatError(
            f"the store's layer {layer} is not a block of the --model ({adapter.n_layers} layers); "
            "expected the model the store was collected from"
        )
    return action_fidelity(adapter, sae, islice(demo_frames(demos, stride=stride), frames), layer, positions)


def format_report(report: dict[str, Any]) -> str:
    """The eval report as aligned ``name value`` lines."""
    lines = [
        f"{name:<30} {value:.6g}" if isinstance(value, float) else f"{name:<30} {value}"
        for name, value in report["metrics"].items()
    ]
    if "pca" in report:
        pca = report["pca"]
        label = f"pca explained variance @k={pca['matched_k']} (L0)"
        if pca.get("k_clipped"):
            label = f"pca explained variance @k={pca['matched_k']} (L0 {pca['l0_k']}, clipped)"
        lines.append(f"{label:<30} {pca['matched_explained_variance']:.6g}")
        if pca.get("k_clipped"):
            lines.append(f"  k clipped to {pca['matched_k']}: {pca['k_clipped']}")
    if "action_fidelity" in report:
        fid = report["action_fidelity"]
        for kind, row in fid["conditions"].items():
            lines.append(f"{'action |a - a_ref| (' + kind + ')':<30} {row['mean_abs_error']:.6g}")
        lines.append(
            f"{'action recovered vs zero/mean':<30} {fid['recovered_vs_zero']:.4g} / {fid['recovered_vs_mean']:.4g}"
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Action fidelity
# --------------------------------------------------------------------------------------------
def _replacement(kind: str, sae: LoadedSAE | None, mean: torch.Tensor | None):
    """``[n, d] -> [n, d]``: what the chosen positions' residuals become under one condition."""
    import torch

    if kind == "sae":
        return lambda x: sae.reconstruct(x.float())[0].to(x.dtype)
    if kind == "zero":
        return torch.zeros_like
    if kind == "mean":
        return lambda x: mean.to(x.dtype).expand_as(x)
    raise ValueError(kind)


def act_with_splice(adapter: VLAAdapter, frame: Frame, layer: int, positions: str, replace: Any) -> np.ndarray:
    """``adapter.act`` with block ``layer``'s output at ``positions`` replaced during the prefill
    pass (the full-length forward; later single-token decode steps are left alone)."""
    import torch

    inputs = adapter.build_inputs(frame.instruction, frame.observation)
    idx, length = select_positions(inputs, positions), inputs.seq_len

    def edit(hidden: torch.Tensor) -> torch.Tensor | None:
        if hidden.shape[1] != length:
            return None
        new = hidden.clone()  # never modify the model's own tensor
        new[:, idx] = replace(hidden[:, idx].reshape(-1, hidden.shape[-1])).reshape(new[:, idx].shape)
        return new

    with torch.no_grad(), block_output_hook(adapter, layer, edit):
        return np.asarray(adapter.act(frame.observation, frame.instruction), dtype=np.float64)


def residual_mean(adapter: VLAAdapter, frames: Sequence[Frame], layer: int, positions: str) -> torch.Tensor:
    """Mean residual after block ``layer`` over the chosen positions of ``frames``."""
    import torch

    rows = []
    for frame in frames:
        inputs = adapter.build_inputs(frame.instruction, frame.observation)
        rows.append(block_residuals(adapter, inputs, layer)[0, select_positions(inputs, positions)].float())
    return torch.cat(rows).mean(0)


def action_fidelity(
    adapter: VLAAdapter,
    sae: LoadedSAE,
    frames: Iterable[Frame],
    layer: int,
    positions: str = "instruction",
    *,
    mean: torch.Tensor | np.ndarray | None = None,
    atol: float = 1e-6,
) -> dict[str, Any]:
    """Actions with the SAE reconstruction spliced in, against the unmodified policy, on logged
    frames; zero- and mean-ablation of the same positions bracket it.

    Per condition: ``mean_abs_error`` (mean over frames and action dimensions of ``|a - a_ref|``),
    ``max_abs_error`` and ``agreement`` (fraction of frames whose action is within ``atol`` in every
    dimension). ``recovered_vs_zero`` / ``recovered_vs_mean`` = ``1 - err_sae / err_ablation``
    (1: the SAE is as good as the real residual; 0: no better than ablating). ``mean`` defaults to
    the mean residual over these frames' positions. :class:`FidelityProbe` scores many SAEs on the
    same frames, running the policy's reference and ablations once."""
    return FidelityProbe(adapter, frames, layer, positions, mean=mean, atol=atol).score(sae)


class FidelityProbe:
    """Action fidelity on fixed frames: the unmodified actions and the zero- and mean-ablation
    conditions are computed once, at construction; :meth:`score` splices one SAE in."""

    def __init__(
        self,
        adapter: VLAAdapter,
        frames: Iterable[Frame],
        layer: int,
        positions: str = "instruction",
        *,
        mean: torch.Tensor | np.ndarray | None = None,
        atol: float = 1e-6,
    ):
        import torch

        self.adapter, self.frames, self.layer, self.positions, self.atol = adapter, list(frames), layer, positions, atol
        if not self.frames:
            raise VlaSteerError("action_fidelity needs at least one frame (logged observation + instruction)")
        self.mean = (
            torch.as_tensor(mean, dtype=torch.float32)
            if mean is not None
            else residual_mean(adapter, self.frames, layer, positions)
        )
        self.reference = np.stack(
            [np.asarray(adapter.act(f.observation, f.instruction), dtype=np.float64) for f in self.frames]
        )
        self.ablations = {kind: self._condition(_replacement(kind, None, self.mean)) for kind in ("zero", "mean")}

    def _condition(self, replace: Any) -> dict[str, float]:
        actions = np.stack([act_with_splice(self.adapter, f, self.layer, self.positions, replace) for f in self.frames])
        diff = np.abs(actions - self.reference)
        return {
            "mean_abs_error": float(diff.mean()),
            "max_abs_error": float(diff.max()),
            "agreement": float((diff <= self.atol).all(axis=1).mean()),
        }

    def score(self, sae: LoadedSAE) -> dict[str, Any]:
        conditions = {"sae": self._condition(_replacement("sae", sae, self.mean)), **self.ablations}
        report: dict[str, Any] = {
            "frames": len(self.frames),
            "layer": self.layer,
            "positions": self.positions,
            "conditions": conditions,
        }
        errors = {k: v["mean_abs_error"] for k, v in conditions.items()}
        for ablation in ("zero", "mean"):
            report[f"recovered_vs_{ablation}"] = (
                1.0 - errors["sae"] / errors[ablation] if errors[ablation] else float("nan")
            )
        return report


def pca_at(curve: list[float] | None, l0: float) -> float | None:
    """The PCA curve at k = round(L0), clipped to 1..len(curve) (None without a curve)."""
    if not curve:
        return None
    return curve[min(max(round(l0), 1), len(curve)) - 1]
