"""SAELens-format SAE directories: validate, load, save (atomically), and use with a store.

A directory holds ``cfg.json``, ``sae_weights.safetensors`` and optionally
``sparsity.safetensors`` (key ``sparsity``: log10 firing frequency), exactly what
``sae_lens.SAE.load_from_disk`` reads, and all a plain SAELens load needs: an input scale
(``expected_average``) is folded into the weights when saving, as sae-lens's own trainer does
(:func:`save_sae`), so the saved SAE takes raw inputs. Directories written before that (and
SAELens's unfolded checkpoints) say ``normalize_activations: "expected_average_only_in"`` and
keep the factor in ``activation_scaler.json``; :class:`LoadedSAE` still reads and applies it, so
``reconstruct(x)`` is always in the input's space.

``import sae_lens`` is slow (~4 s): it happens inside the functions that need it.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vla_steer.errors import ModelError
from vla_steer.files import (
    atomic_dir,
    check_finite,
    check_safetensors,
    file_sha256,
    read_json_object,
    read_optional_json,
    weights_sha256,
)

if TYPE_CHECKING:
    import torch
    from sae_lens import SAE

    from interp.activations import ActivationStore

CFG_FILE = "cfg.json"
WEIGHTS_FILE = "sae_weights.safetensors"
SPARSITY_FILE = "sparsity.safetensors"
SCALER_FILE = "activation_scaler.json"
#: cfg.json metadata key under which vla-steer records provenance.
PROVENANCE_KEY = "vla_steer"
#: The cfg.json metadata key of the digest of the weights of the model an SAE's data came from.
MODEL_DIGEST_KEY = "model_weights_sha256"
SCALED_MODE = "expected_average_only_in"


class SAEFormatError(ModelError):
    """A directory that is not a loadable SAELens SAE, or does not fit the data it is used on."""


def known_architectures(training: bool = False) -> list[str]:
    from sae_lens.registry import SAE_CLASS_REGISTRY, SAE_TRAINING_CLASS_REGISTRY

    return sorted(SAE_TRAINING_CLASS_REGISTRY if training else SAE_CLASS_REGISTRY)


def read_sae_config(path: Path | str, training: bool = False) -> dict[str, Any]:
    """``cfg.json`` of an SAE directory, checked: present, a JSON object, a known architecture
    (one with a training class when ``training``), integer widths, and the weights file."""
    path = Path(path)
    cfg = check_sae_dir(path)
    arch = cfg.get("architecture", "standard")  # pre-6.0 configs have none: SAELens treats them as standard
    valid = known_architectures(training)
    if arch not in valid:
        what = "that sae-lens can train (fine-tune)" if training else "that sae-lens knows"
        raise SAEFormatError(
            f"{path / CFG_FILE}: architecture {arch!r} is not one {what}; expected one of {', '.join(valid)}"
        )
    return cfg


def check_sae_dir(path: Path | str) -> dict[str, Any]:
    """``cfg.json`` of an SAE directory, checked without importing sae-lens or reading the weights:
    a JSON object with integer widths, and a weights file whose safetensors header is whole (a
    truncated copy is refused)."""
    path = Path(path)
    if not path.is_dir():
        raise SAEFormatError(f"{path}: not a directory; expected a SAELens SAE directory ({CFG_FILE}, {WEIGHTS_FILE})")
    cfg_file = path / CFG_FILE
    cfg = read_json_object(
        cfg_file,
        SAEFormatError,
        missing=f"{cfg_file} is missing: a SAELens SAE directory needs {CFG_FILE} and {WEIGHTS_FILE}",
    )
    for key in ("d_in", "d_sae"):
        if isinstance(cfg.get(key), bool) or not isinstance(cfg.get(key), int) or cfg[key] < 1:
            raise SAEFormatError(f"{cfg_file}: {key!r} is {cfg.get(key)!r}; expected a positive integer")
    if not (path / WEIGHTS_FILE).is_file():
        raise SAEFormatError(f"{path / WEIGHTS_FILE} is missing: the SAE's weights (safetensors)")
    check_safetensors(path / WEIGHTS_FILE, SAEFormatError, "expected the SAE's weights (safetensors)")
    return cfg


def sae_site(path: Path | str) -> dict[str, Any]:
    """Where an SAE was trained, from its ``cfg.json`` metadata: ``hook_layer``, ``positions`` and
    ``hook_name`` (the module path, which names the layer group; None where the file does not say,
    e.g. an SAE from another tool)."""
    meta = read_sae_config(path).get("metadata") or {}
    return {key: meta.get(key) for key in ("hook_layer", "positions", "hook_name")}


def sae_beside_model(model_dir: Path | str, layer: int, positions: str = "instruction") -> Path | None:
    """The SAE shipped beside a checkpoint, in ``<model dir>-saes/<name>/``, that was trained at
    ``layer`` on ``positions`` (its cfg.json metadata; where several were, the first by name); None
    if there is none."""
    model_dir = Path(model_dir)
    folder = model_dir.parent / f"{model_dir.name}-saes"
    for path in sorted(folder.glob(f"*/{CFG_FILE}")) if folder.is_dir() else []:
        site = sae_site(path.parent)
        if (site["hook_layer"], site["positions"]) == (layer, positions):
            return path.parent
    return None


@dataclass
class LoadedSAE:
    """A SAELens SAE plus the input scale its directory records (None: inputs as they are)."""

    sae: SAE
    path: Path | None = None
    input_scale: float | None = None

    @property
    def d_in(self) -> int:
        return int(self.sae.cfg.d_in)

    @property
    def d_sae(self) -> int:
        return int(self.sae.cfg.d_sae)

    @property
    def architecture(self) -> str:
        return self.sae.cfg.architecture()

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.sae.encode(x * self.input_scale if self.input_scale else x)

    def decode(self, features: torch.Tensor) -> torch.Tensor:
        """``features`` back in the input's space (the recorded scale undone). SAELens's per-token
        normalisations (``constant_norm_rescale``, ``layer_norm``) undo the statistics of the
        last :meth:`encode` call, so decode right after encoding the same rows; leading axes
        may be added in front of them (e.g. ``[2, *x.shape[:-1], d_sae]``)."""
        x_hat = self.sae.decode(features)
        return x_hat / self.input_scale if self.input_scale else x_hat

    def reconstruct(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(x_hat, features)`` with ``x_hat`` in ``x``'s space (the recorded scale undone)."""
        features = self.encode(x)
        return self.decode(features), features

    def feature_change(self, x: torch.Tensor, feature: int, value: float) -> torch.Tensor:
        """How much this SAE's reconstruction of ``x`` [..., d_in] moves, in ``x``'s space, when
        latent ``feature`` is set to ``value``: ``decode(z') - decode(z)`` with ``z = encode(x)``
        and ``z'`` equal to ``z`` but for ``z'[..., feature] = value``. This includes whatever
        the SAE's own decode applies per token (``constant_norm_rescale`` scales by
        ``|x| / sqrt(d_in)``; a TopK SAE with ``rescale_acts_by_decoder_norm`` uses unit rows)
        and is exactly zero on tokens where ``z[..., feature] == value``."""
        import torch

        z = self.encode(x)
        delta = value - z[..., feature]
        z_set = z.clone()
        z_set[..., feature] = value
        both = self.decode(torch.stack([z_set, z]))  # one decode: per-token statistics of this encode
        return torch.where((delta == 0)[..., None], torch.zeros_like(both[0]), both[0] - both[1])

    def require_store_width(self, store: ActivationStore) -> None:
        store.require_width(self.d_in, f"the SAE in {self.path or 'memory'}")


def load_sae(path: Path | str, *, training: bool = False, device: str = "cpu", dtype: str | None = None) -> LoadedSAE:
    """Load a SAELens directory (inference class, or its ``*TrainingSAE`` when ``training``); a
    weight holding nan or inf is refused (SAEFormatError naming it)."""
    from sae_lens import SAE, TrainingSAE

    path = Path(path)
    cfg = read_sae_config(path, training)
    cls = TrainingSAE if training else SAE
    try:
        sae = cls.load_from_disk(path, device=device, dtype=dtype)
    except (OSError, ValueError, KeyError, RuntimeError, TypeError) as err:
        raise SAEFormatError(
            f"{path}: cannot load as a SAELens {cfg.get('architecture', 'standard')} SAE: {err}"
        ) from None
    check_finite(sae.state_dict(), path, SAEFormatError)
    return LoadedSAE(sae, path, _input_scale(path, cfg))


def _input_scale(path: Path, cfg: Mapping[str, Any]) -> float | None:
    if cfg.get("normalize_activations") != SCALED_MODE:
        return None
    scaler = path / SCALER_FILE
    data = read_optional_json(scaler)
    factor = data.get("scaling_factor") if isinstance(data, dict) else None
    if not isinstance(factor, (int, float)) or not math.isfinite(factor) or factor <= 0:
        raise SAEFormatError(
            f"{scaler}: missing or without a positive 'scaling_factor'; {CFG_FILE} says inputs are "
            f"scaled ({SCALED_MODE}), so the factor is needed"
        )
    return float(factor)


def set_normalization(sae: SAE, mode: str) -> None:
    """Switch a SAELens SAE's runtime input normalisation (``none``, ``constant_norm_rescale``,
    ``expected_average_only_in``); weights are untouched."""
    sae.cfg.normalize_activations = mode
    sae._setup_activation_normalization()  # SAELens has no public setter; this rebuilds its in/out fns


def save_sae(
    sae: SAE,
    path: Path | str,
    *,
    sparsity: torch.Tensor | None = None,
    input_scale: float | None = None,
    provenance: Mapping[str, Any] | None = None,
    model_name: str | None = None,
    hook_name: str | None = None,
    store: ActivationStore | None = None,
) -> Path:
    """Write a SAELens directory atomically (a ``*TrainingSAE`` is saved in inference format).

    ``provenance`` lands in ``cfg.json`` metadata under :data:`PROVENANCE_KEY`. ``input_scale``
    says ``sae`` expects inputs multiplied by that factor: it is folded into the saved weights
    with sae-lens's own ``fold_activation_norm_scaling_factor`` (``W_enc * s``, ``W_dec / s``,
    ``b_dec / s``; ``normalize_activations: "none"``), so ``sae_lens.SAE.load_from_disk`` gives
    an SAE that takes raw inputs and reconstructs in their space; the factor is recorded in the
    provenance as ``input_scale_folded``. ``sae`` itself is left unchanged (a copy is folded).
    ``store``: the activation store it was trained on; its model, hook, layer and positions become
    the metadata's ``model_name``, ``hook_name``, ``hook_layer`` and ``positions`` (the value of
    ``vla-steer activations --positions``), and the digest of that model's weights, where the store
    records one, :data:`MODEL_DIGEST_KEY`."""
    import copy

    from sae_lens import TrainingSAE
    from safetensors.torch import save_file

    meta = sae.cfg.metadata
    if store is not None:
        model_name, hook_name = model_name or str(store.attrs["model"]), hook_name or str(store.attrs["hook"])
        meta["hook_layer"], meta["positions"] = int(store.attrs["layer"]), str(store.attrs["positions"])
        # the model the store's rows came from (None where it records none: not a base SAE's model)
        meta[MODEL_DIGEST_KEY] = store.weights_sha256
    if provenance is not None:
        meta[PROVENANCE_KEY] = json.loads(json.dumps(dict(provenance), default=str))
    if model_name is not None:
        meta.model_name = model_name
    if hook_name is not None:
        meta.hook_name = hook_name
    if input_scale is not None:
        if not input_scale > 0:
            raise SAEFormatError(f"input scale {input_scale!r} for {path}: expected a positive factor")
        record = dict(meta[PROVENANCE_KEY]) if PROVENANCE_KEY in meta else {}
        meta[PROVENANCE_KEY] = {**record, "input_scale_folded": float(input_scale)}
        sae = copy.deepcopy(sae)
        sae.fold_activation_norm_scaling_factor(float(input_scale))
        set_normalization(sae, "none")
    with atomic_dir(path) as tmp:
        (sae.save_inference_model if isinstance(sae, TrainingSAE) else sae.save_model)(tmp)
        if sparsity is not None:
            save_file({"sparsity": sparsity.detach().float().cpu().contiguous()}, tmp / SPARSITY_FILE)
    return Path(path)


def ship_sae(sae_dir: Path | str, model_dir: Path | str, out: Path | str) -> Path:
    """Copy an SAE directory to ``out`` (atomically) as an SAE of ``model_dir``: its cfg.json gains
    the model's weights digest (:data:`MODEL_DIGEST_KEY`), so it can be checked against the
    checkpoint it is shipped beside. Refused (SAEFormatError naming the file) where the SAE records
    another model: another weights digest, or (an SAE from before the digest) another model name."""
    sae_dir, model_dir = Path(sae_dir), Path(model_dir).expanduser().resolve()
    if not model_dir.is_dir():
        raise ModelError(f"model directory not found: {model_dir}")
    weights = weights_sha256(model_dir)
    meta = load_sae(sae_dir).sae.cfg.metadata  # a readable SAELens directory, or its error
    recorded, name = meta.get(MODEL_DIGEST_KEY), meta.get("model_name")
    if recorded is not None and recorded != weights:
        raise SAEFormatError(
            f"{sae_dir / CFG_FILE}: metadata.{MODEL_DIGEST_KEY} is {recorded[:12]}...; {model_dir} has "
            f"{weights[:12]}...: the SAE was trained on another model's residuals"
        )
    if recorded is None and name is not None and Path(str(name)).name != model_dir.name:
        raise SAEFormatError(
            f"{sae_dir / CFG_FILE}: metadata.model_name is {name!r}; expected {model_dir.name!r} ({model_dir})"
        )
    with atomic_dir(out) as tmp:
        for path in sorted(p for p in sae_dir.iterdir() if p.is_file()):
            shutil.copy2(path, tmp / path.name)
        cfg = json.loads((tmp / CFG_FILE).read_text())
        cfg.setdefault("metadata", {})[MODEL_DIGEST_KEY] = weights
        (tmp / CFG_FILE).write_text(json.dumps(cfg))
    return Path(out)


def sae_provenance(loaded: LoadedSAE) -> dict[str, Any]:
    """How to identify an SAE input: its path, the weights' content hash, its architecture."""
    record: dict[str, Any] = {"architecture": loaded.architecture, "d_in": loaded.d_in, "d_sae": loaded.d_sae}
    if loaded.path is not None:
        record.update(path=str(loaded.path), weights_sha256=file_sha256(loaded.path / WEIGHTS_FILE))
    return record
