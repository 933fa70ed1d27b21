"""Stage 1: train an SAE on a base language model's residuals with sae-lens's own trainer.

This plays the part of the SAELens Gemma-2B SAE for the embedded model. The SAE is one of
sae-lens's training classes (:data:`ARCHITECTURES`: ``StandardTrainingSAE`` (ReLU + L1),
``TopKTrainingSAE``, ``BatchTopKTrainingSAE`` (saved, as sae-lens saves it, as a JumpReLU SAE with
the learnt threshold) or ``JumpReLUTrainingSAE``); ``sae_lens.SAETrainer`` trains it
from an :class:`~interp.activations.ActivationStore` stream (shuffled, out of core). Two things
differ from sae-lens's defaults, both for non-LLM-sized data: ``b_dec`` starts at the data mean
(v6 starts it at zero, which leaves features dead on offset activations), and the
expected-average input scale is estimated on the store before training (sae-lens folds it into the
weights at the end, so the saved SAE takes raw inputs).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from interp.activations import ActivationStore
from sae.io import load_sae, save_sae
from sae.metrics import evaluate_sae
from vla_steer.errors import ModelError, UnknownNameError
from vla_steer.files import provenance, read_json_object, write_json_atomic

ARCHITECTURES = ("standard", "topk", "batchtopk", "jumprelu")
#: Architectures whose sparsity is set by ``k`` (active latents per token, or per token on average).
K_ARCHITECTURES = ("topk", "batchtopk")
STAGE1_NORMALIZATIONS = ("expected_average", "none")


@dataclass
class PretrainConfig:
    """Stage-1 hyperparameters. ``l1_coefficient`` is the architecture's sparsity coefficient:
    ``l1_coefficient`` of ``standard`` (default :data:`DEFAULT_L1`), ``l0_coefficient`` of
    ``jumprelu`` (default :data:`DEFAULT_L0`); ``k`` applies to ``topk`` / ``batchtopk`` only
    (default :data:`DEFAULT_K`): giving one for an architecture without it is refused, not
    ignored. ``normalization`` ``expected_average`` scales inputs to norm sqrt(d_in) while training."""

    d_sae: int = 1024
    architecture: str = "standard"
    l1_coefficient: float | None = None
    l1_warm_up_fraction: float = 0.05
    k: float | None = None
    lr: float = 3e-4
    batch_size: int = 256
    epochs: int = 10
    normalization: str = "expected_average"
    seed: int = 0
    device: str | None = None
    dead_feature_window: int = 1000
    norm_estimate_rows: int | None = None  # rows for the mean and mean norm; None: all

    def validate(self) -> None:
        if self.architecture not in ARCHITECTURES:
            raise UnknownNameError("stage-1 architecture", self.architecture, ARCHITECTURES)
        if self.normalization not in STAGE1_NORMALIZATIONS:
            raise UnknownNameError("stage-1 normalization", self.normalization, STAGE1_NORMALIZATIONS)
        check_sparsity_options(self.architecture, self.k, self.l1_coefficient, "stage-1")


def check_sparsity_options(architecture: str, k: float | None, coefficient: float | None, what: str) -> None:
    """Refuse ``k`` for an architecture without one, and a sparsity coefficient for a k-architecture
    (one line naming the option and what the architecture takes instead)."""
    if architecture in K_ARCHITECTURES and coefficient is not None:
        raise ModelError(
            f"{what} {architecture} SAEs have no L1 coefficient (nor an L0 one: k sets their sparsity), so "
            f"l1_coefficient / --l1 {coefficient:g} would be ignored; leave it out or use --architecture "
            "standard / jumprelu"
        )
    if architecture not in K_ARCHITECTURES and k is not None:
        raise ModelError(
            f"k / --k {k:g} is the number of active latents of a topk / batchtopk SAE; a "
            f"{architecture} SAE would ignore it: leave it out or use --architecture topk / batchtopk"
        )
    if k is not None and not k > 0:
        raise ModelError(f"k / --k is {k:g}; expected a positive number of active latents")


DEFAULT_L1 = 5.0
#: Stage-1 ``l0_coefficient`` of a JumpReLU SAE (its L0 term, per token, against the summed MSE).
DEFAULT_L0 = 0.5
DEFAULT_K = 32


def resolve_device(device: str | None) -> str:
    import torch

    return device or ("cuda" if torch.cuda.is_available() else "cpu")


def new_training_sae(
    architecture: str,
    d_in: int,
    d_sae: int,
    device: str,
    normalize_activations: str = "none",
    *,
    k: float | None = None,
    coefficient: float | None = None,
    warm_up_steps: int = 0,
) -> Any:
    """A fresh, sae-lens-initialised training SAE (its own class and config) of ``architecture``:
    ``k`` for topk / batchtopk, ``coefficient`` the sparsity coefficient of standard (L1) or
    jumprelu (L0); None: :data:`DEFAULT_K` / :data:`DEFAULT_L1` / :data:`DEFAULT_L0`."""
    import sae_lens

    if architecture not in ARCHITECTURES:
        raise UnknownNameError("architecture", architecture, ARCHITECTURES)
    check_sparsity_options(architecture, k, coefficient, "the")
    common = dict(d_in=d_in, d_sae=d_sae, device=device, normalize_activations=normalize_activations)
    if architecture == "topk":
        k_int = DEFAULT_K if k is None else int(k)
        if k_int != k and k is not None:
            raise ModelError(f"k / --k is {k:g}; a topk SAE keeps a whole number of latents per token")
        return sae_lens.TopKTrainingSAE(sae_lens.TopKTrainingSAEConfig(k=k_int, **common))
    if architecture == "batchtopk":
        return sae_lens.BatchTopKTrainingSAE(
            sae_lens.BatchTopKTrainingSAEConfig(k=float(DEFAULT_K if k is None else k), **common)
        )
    if architecture == "jumprelu":
        return sae_lens.JumpReLUTrainingSAE(
            sae_lens.JumpReLUTrainingSAEConfig(
                l0_coefficient=DEFAULT_L0 if coefficient is None else coefficient,
                l0_warm_up_steps=warm_up_steps,
                **common,
            )
        )
    return sae_lens.StandardTrainingSAE(
        sae_lens.StandardTrainingSAEConfig(
            l1_coefficient=DEFAULT_L1 if coefficient is None else coefficient, l1_warm_up_steps=warm_up_steps, **common
        )
    )


def build_training_sae(d_in: int, config: PretrainConfig, total_steps: int, device: str) -> Any:
    """A fresh sae-lens training SAE of the configured architecture."""
    norm = "expected_average_only_in" if config.normalization == "expected_average" else "none"
    return new_training_sae(
        config.architecture,
        d_in,
        config.d_sae,
        device,
        norm,
        k=config.k,
        coefficient=config.l1_coefficient,
        warm_up_steps=int(config.l1_warm_up_fraction * total_steps),
    )


def pretrain(acts: Path | str, out: Path | str, config: PretrainConfig = PretrainConfig()) -> Path:
    """Train a stage-1 SAE on the store ``acts`` and save a SAELens directory at ``out``."""
    import torch
    from sae_lens import SAETrainer
    from sae_lens.config import SAETrainerConfig

    config.validate()
    device = resolve_device(config.device)
    with ActivationStore(acts) as store:
        store.require_rows()
        total_samples = config.epochs * store.n_rows
        steps = max(1, total_samples // config.batch_size)
        torch.manual_seed(config.seed)
        sae = build_training_sae(store.d_model, config, steps, device)
        mean, mean_norm = store.mean_and_norm(config.norm_estimate_rows)
        scale = store.d_model**0.5 / mean_norm if config.normalization == "expected_average" else 1.0
        with torch.no_grad():
            sae.b_dec.copy_(torch.as_tensor(mean * scale, dtype=sae.b_dec.dtype))
        trainer_cfg = SAETrainerConfig(
            total_training_samples=steps * config.batch_size,
            train_batch_size_samples=config.batch_size,
            lr=config.lr,
            lr_end=config.lr,
            device=device,
            autocast=device.startswith("cuda"),
            dead_feature_window=min(config.dead_feature_window, steps),
            feature_sampling_window=steps,
        )
        trainer = SAETrainer(
            trainer_cfg, sae, data_provider=store.stream(config.batch_size, seed=config.seed, device=device)
        )
        if config.normalization == "expected_average":
            trainer.activation_scaler.scaling_factor = scale  # fit() keeps a preset factor, then folds it
        trained = trainer.fit()
        record = provenance(
            stage="pretrain",
            mode="scratch",  # as `sae finetune` records its mode: a fresh SAE trained on this store
            seed=config.seed,
            config=asdict(config),
            store=store.fingerprint(),
            input_scale_folded=float(scale),
            steps=steps,
        )
        saved = save_sae(trained, out, sparsity=trainer.log_feature_sparsity, provenance=record, store=store)
        write_training_metrics(saved, store)
        return saved


TRAINING_METRICS_FILE = "training_metrics.json"
#: Rows of the training store the final metrics are measured on (the first ones; fast at any size).
TRAINING_METRICS_ROWS = 50_000


def write_training_metrics(sae_dir: Path | str, store: Any, max_rows: int = TRAINING_METRICS_ROWS) -> dict[str, Any]:
    """Final MSE, explained variance, L0 and dead fraction of the saved SAE (loaded back, so the
    numbers are the saved file's) on the first ``max_rows`` rows of its training store, written to
    ``sae_dir/training_metrics.json``. In-sample numbers: `sae eval` on a held-out store is the test."""
    metrics = evaluate_sae(load_sae(sae_dir), store, max_rows=max_rows)
    report = {
        "scored_on": f"training store {store.path} (first {int(metrics['rows'])} rows: in-sample)",
        "metrics": metrics,
    }
    write_json_atomic(Path(sae_dir) / TRAINING_METRICS_FILE, report)
    return report


def read_training_metrics(sae_dir: Path | str) -> dict[str, Any]:
    """``training_metrics.json`` of a stage-1 SAE directory."""
    return read_json_object(
        Path(sae_dir) / TRAINING_METRICS_FILE, expected="expected a `vla-steer sae pretrain` directory"
    )


def format_training_metrics(report: dict[str, Any]) -> str:
    """One line: what `vla-steer sae pretrain` prints when it finishes."""
    m = report["metrics"]
    return (
        f"final mse {m['mse']:.4g} (per element), explained variance {m['explained_variance']:.3f}, "
        f"L0 {m['l0']:.1f}, dead {m['dead_fraction']:.1%}, on the {report['scored_on']}"
    )
