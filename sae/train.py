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

from vla_steer.errors import ModelError, UnknownNameError

ARCHITECTURES = ("standard", "topk")
STAGE1_NORMALIZATIONS = ("expected_average", "none")


@dataclass
class PretrainConfig:
    """Stage-1 hyperparameters. ``l1_coefficient`` applies to ``standard`` only (default
    :data:`DEFAULT_L1`), ``k`` to ``topk`` only (default :data:`DEFAULT_K`): giving one for the
    other architecture is refused, not ignored. ``normalization`` ``expected_average`` scales
    inputs to norm sqrt(d_in) while training."""

    d_sae: int = 1024
    architecture: str = "standard"
    l1_coefficient: float | None = None
    l1_warm_up_fraction: float = 0.05
    k: int | None = None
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
        if self.architecture == "topk" and self.l1_coefficient is not None:
            raise ModelError(f"stage-1 topk SAEs have no L1 coefficient (k sets their sparsity), so l1_coefficient / "
                             f"--l1 {self.l1_coefficient:g} would be ignored; leave it out or use --architecture standard")
        if self.architecture != "topk" and self.k is not None:
            raise ModelError(f"k / --k {self.k} is the number of active latents of a topk SAE; a {self.architecture} "
                             "SAE would ignore it: leave it out or use --architecture topk")


DEFAULT_L1 = 5.0
DEFAULT_K = 32


def resolve_device(device: str | None) -> str:
    import torch

    return device or ("cuda" if torch.cuda.is_available() else "cpu")


def build_training_sae(d_in: int, config: PretrainConfig, total_steps: int, device: str) -> Any:
    """A fresh sae-lens training SAE of the configured architecture."""
    import sae_lens

    norm = "expected_average_only_in" if config.normalization == "expected_average" else "none"
    common = dict(d_in=d_in, d_sae=config.d_sae, device=device, normalize_activations=norm)
    if config.architecture == "topk":
        k = DEFAULT_K if config.k is None else config.k
        return sae_lens.TopKTrainingSAE(sae_lens.TopKTrainingSAEConfig(k=k, **common))
    warm = int(config.l1_warm_up_fraction * total_steps)
    l1 = DEFAULT_L1 if config.l1_coefficient is None else config.l1_coefficient
    return sae_lens.StandardTrainingSAE(sae_lens.StandardTrainingSAEConfig(
        l1_coefficient=l1, l1_warm_up_steps=warm, **common))


def pretrain(acts: Path | str, out: Path | str, config: PretrainConfig = PretrainConfig()) -> Path:
    """Train a stage-1 SAE on the store ``acts`` and save a SAELens directory at ``out``."""
    import torch
    from sae_lens import SAETrainer
    from sae_lens.config import SAETrainerConfig

    from interp.activations import ActivationStore
    from sae.io import save_sae
    from vla_steer.files import provenance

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
        saved = save_sae(trained, out, sparsity=trainer.log_feature_sparsity, provenance=record,
                         model_name=str(store.attrs["model"]), hook_name=str(store.attrs["hook"]))
        write_training_metrics(saved, store)
        return saved


TRAINING_METRICS_FILE = "training_metrics.json"
#: Rows of the training store the final metrics are measured on (the first ones; fast at any size).
TRAINING_METRICS_ROWS = 50_000


def write_training_metrics(sae_dir: Path | str, store: Any, max_rows: int = TRAINING_METRICS_ROWS) -> dict[str, Any]:
    """Final MSE, explained variance, L0 and dead fraction of the saved SAE (loaded back, so the
    numbers are the saved file's) on the first ``max_rows`` rows of its training store, written to
    ``sae_dir/training_metrics.json``. In-sample numbers: `sae eval` on a held-out store is the test."""
    from sae.io import load_sae
    from sae.metrics import evaluate_sae
    from vla_steer.files import write_json_atomic

    metrics = evaluate_sae(load_sae(sae_dir), store, max_rows=max_rows)
    report = {"scored_on": f"training store {store.path} (first {int(metrics['rows'])} rows: in-sample)",
              "metrics": metrics}
    write_json_atomic(Path(sae_dir) / TRAINING_METRICS_FILE, report)
    return report


def read_training_metrics(sae_dir: Path | str) -> dict[str, Any]:
    """``training_metrics.json`` of a stage-1 SAE directory."""
    import json

    return json.loads((Path(sae_dir) / TRAINING_METRICS_FILE).read_text())


def format_training_metrics(report: dict[str, Any]) -> str:
    """One line: what `vla-steer sae pretrain` prints when it finishes."""
    m = report["metrics"]
    return (f"final mse {m['mse']:.4g} (per element), explained variance {m['explained_variance']:.3f}, "
            f"L0 {m['l0']:.1f}, dead {m['dead_fraction']:.1%}, on the {report['scored_on']}")

