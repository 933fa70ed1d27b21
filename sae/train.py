"""Stage 1: train an SAE on a base language model's residuals with sae-lens's own trainer.

This plays the part of the SAELens Gemma-2B SAE for the embedded model. The SAE is a
``StandardTrainingSAE`` (ReLU + L1) or a ``TopKTrainingSAE``; ``sae_lens.SAETrainer`` trains it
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

from steering.errors import UnknownNameError

ARCHITECTURES = ("standard", "topk")
STAGE1_NORMALIZATIONS = ("expected_average", "none")


@dataclass
class PretrainConfig:
    """Stage-1 hyperparameters. ``l1_coefficient`` applies to ``standard``, ``k`` to ``topk``;
    ``normalization`` ``expected_average`` scales inputs to norm sqrt(d_in) while training."""

    d_sae: int = 1024
    architecture: str = "standard"
    l1_coefficient: float = 5.0
    l1_warm_up_fraction: float = 0.05
    k: int = 32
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


def resolve_device(device: str | None) -> str:
    import torch

    return device or ("cuda" if torch.cuda.is_available() else "cpu")


def build_training_sae(d_in: int, config: PretrainConfig, total_steps: int, device: str) -> Any:
    """A fresh sae-lens training SAE of the configured architecture."""
    import sae_lens

    norm = "expected_average_only_in" if config.normalization == "expected_average" else "none"
    common = dict(d_in=d_in, d_sae=config.d_sae, device=device, normalize_activations=norm)
    if config.architecture == "topk":
        return sae_lens.TopKTrainingSAE(sae_lens.TopKTrainingSAEConfig(k=config.k, **common))
    warm = int(config.l1_warm_up_fraction * total_steps)
    return sae_lens.StandardTrainingSAE(sae_lens.StandardTrainingSAEConfig(
        l1_coefficient=config.l1_coefficient, l1_warm_up_steps=warm, **common))


def pretrain(acts: Path | str, out: Path | str, config: PretrainConfig = PretrainConfig()) -> Path:
    """Train a stage-1 SAE on the store ``acts`` and save a SAELens directory at ``out``."""
    import torch
    from sae_lens import SAETrainer
    from sae_lens.config import SAETrainerConfig

    from interp.activations import ActivationStore
    from sae.io import save_sae
    from steering.files import provenance

    config.validate()
    device = resolve_device(config.device)
    with ActivationStore(acts) as store:
        store.require_rows()
        total_samples = config.epochs * store.n_rows
        steps = max(1, total_samples // config.batch_size)
        torch.manual_seed(config.seed)
        sae = build_training_sae(store.d_model, config, steps, device)
        mean, mean_norm = store.mean_and_norm(config.norm_estimate_rows)
        scale = store.d_model ** 0.5 / mean_norm if config.normalization == "expected_average" else 1.0
        with torch.no_grad():
            sae.b_dec.copy_(torch.as_tensor(mean * scale, dtype=sae.b_dec.dtype))
        trainer_cfg = SAETrainerConfig(
            total_training_samples=steps * config.batch_size, train_batch_size_samples=config.batch_size,
            lr=config.lr, lr_end=config.lr, device=device, autocast=device.startswith("cuda"),
            dead_feature_window=min(config.dead_feature_window, steps), feature_sampling_window=steps,
        )
        trainer = SAETrainer(trainer_cfg, sae, data_provider=store.stream(config.batch_size, seed=config.seed,
                                                                            device=device))
        if config.normalization == "expected_average":
            trainer.activation_scaler.scaling_factor = scale  # fit() keeps a preset factor, then folds it
        trained = trainer.fit()
        record = provenance(stage="pretrain", config=asdict(config), store=store.fingerprint(),
                            input_scale_folded=float(scale), steps=steps)
        return save_sae(trained, out, sparsity=trainer.log_feature_sparsity, provenance=record,
                        model_name=str(store.attrs["model"]), hook_name=str(store.attrs["hook"]))

