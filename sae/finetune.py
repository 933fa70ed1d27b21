"""Stage 2: fine-tune a pretrained SAE on a VLA's residuals (by default only its encoder).

Modes (``FinetuneConfig.mode``, ``--mode``), on the same data and step budget:

``encoder``       the paper's: the pretrained dictionary is kept and remapped, ``W_dec`` and ``b_dec``
                  frozen (their content hash is checked unchanged at the end);
``encoder_bdec``  ``W_dec`` frozen, ``b_dec`` trained with the encoder;
``full``          every parameter trained, starting from the pretrained SAE;
``scratch``       a fresh SAE of the same width (sae-lens's own initialisation, seeded; ``b_dec`` at
                  the data mean as in stage 1) trained on the VLA residuals alone.

``FinetuneConfig.architecture`` (``--architecture``) picks the sae-lens training class (standard,
topk, batchtopk, jumprelu; default: the one the base was trained as, which sae-lens records in
``cfg.json`` metadata; a BatchTopK SAE is saved as JumpReLU but fine-tunes as BatchTopK), and ``k``
(``--k``) its active latents; another architecture than the base's starts from the base's
``W_enc``, ``b_enc``, ``W_dec``, ``b_dec`` (and a BatchTopK threshold from a JumpReLU one).
Every trained parameter (``W_enc``, ``b_enc``, a JumpReLU threshold, ...) is trained with Adam
(torch's fused kernel where it has one), then sae-lens's ``post_optimizer_step``. The loss is sae-lens's own
``training_forward_pass`` (squared error summed over dimensions, plus the architecture's sparsity
term, for ``standard`` ``l1 * |f * ||W_dec|| |_1``), so this loop and ``sae_lens.SAETrainer`` optimise
the same objective. ``FinetuneConfig.l1_coefficient`` (``--l1``) sets the architecture's own sparsity
coefficient, the one term of its ``get_coefficients()`` (:func:`sparsity_coefficient`):
``l1_coefficient`` for ``standard`` and ``gated``, ``l0_coefficient`` for ``jumprelu``; TopK-style SAEs
have none (``k`` sets their sparsity), and giving one for them is refused rather than ignored.
What differs from sae-lens's trainer is the bookkeeping: epochs over an out-of-core store, safetensors +
JSON checkpoints (no pickles) with exact resume, no per-step host syncs, AMP (bf16) on a GPU.

Normalisation modes (``FinetuneConfig.normalization``); none rescales the frozen decoder while training:

``none``              raw inputs (the paper's choice).
``l2``                per token, ``x * sqrt(d_in) / |x|``; the reconstruction is scaled back per token.
                      This is SAELens's ``constant_norm_rescale``, recorded in ``cfg.json`` and applied
                      at run time by SAELens itself, so the saved SAE takes raw inputs.
``expected_average``  one factor ``s = sqrt(d_in) / E|x|`` (Anthropic's scaling), estimated on the
                      store; the loss is in the scaled space and the decoder stays frozen while
                      training. The saved SAE has ``s`` folded in as sae-lens's trainer does
                      (``W_enc * s``, ``W_dec / s``, ``b_dec / s``: the same dictionary directions),
                      so a plain ``sae_lens.SAE.load_from_disk`` takes raw inputs;
                      ``FinetuneResult.sae`` stays unfolded, with ``input_scale`` = ``s``.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from interp.activations import ActivationStore
from sae.io import load_sae, sae_provenance, save_sae, set_normalization
from sae.train import ARCHITECTURES, K_ARCHITECTURES, new_training_sae, resolve_device
from vla_steer.errors import ModelError, UnknownNameError
from vla_steer.files import atomic_dir, provenance, read_json_object, read_optional_json, write_json_atomic

if TYPE_CHECKING:
    import torch

    from interp.activations import ActivationStore
    from sae.io import LoadedSAE

#: Our mode -> the SAELens ``normalize_activations`` value the saved SAE carries.
NORMALIZATIONS: dict[str, str] = {
    "none": "none",
    "l2": "constant_norm_rescale",
    "expected_average": "expected_average_only_in",
}
#: Mode -> the parameters it keeps frozen.
MODES: dict[str, tuple[str, ...]] = {
    "encoder": ("W_dec", "b_dec"),
    "encoder_bdec": ("W_dec",),
    "full": (),
    "scratch": (),
}
FROZEN = MODES["encoder"]
CHECKPOINT_FORMAT = "vla-steer-sae-finetune-checkpoint/1"
#: The paper's L1 coefficient (appendix 8.3): the default where the sparsity term is an L1 penalty.
DEFAULT_L1 = 3e-5
#: Config fields a resumed run may change (everything else must match the checkpoint).
RESUMABLE_CHANGES = ("epochs", "checkpoint_every", "log_every", "keep_checkpoints")


@dataclass
class FinetuneConfig:
    """Fine-tuning. Defaults are the paper's (appendix 8.3: encoder only); ``amp`` / ``device``
    None mean "on a GPU when there is one". ``checkpoint_every`` is in steps (0: epoch ends only).
    ``architecture`` / ``k`` None: the base's (see the module docstring)."""

    lr: float = 1e-4
    batch_size: int = 128
    l1_coefficient: float | None = None  # the sparsity coefficient; None: see sparsity_coefficient()
    normalization: str = "none"
    epochs: int = 10
    seed: int = 0
    adam_beta1: float = 0.9
    adam_beta2: float = 0.999
    max_grad_norm: float | None = 1.0
    amp: bool | None = None
    device: str | None = None
    checkpoint_every: int = 1000
    log_every: int = 50
    dead_feature_window: int = 1000
    buffer_rows: int | None = None
    scale_estimate_rows: int | None = None  # None: every row (one extra pass, exact)
    keep_checkpoints: bool = False
    mode: str = "encoder"
    architecture: str | None = None
    k: float | None = None

    def validate(self) -> None:
        if self.normalization not in NORMALIZATIONS:
            raise UnknownNameError("normalization", self.normalization, list(NORMALIZATIONS))
        if self.mode not in MODES:
            raise UnknownNameError("fine-tuning mode", self.mode, list(MODES))
        if self.architecture is not None and self.architecture not in ARCHITECTURES:
            raise UnknownNameError("architecture", self.architecture, ARCHITECTURES)
        for name in ("batch_size", "epochs", "log_every"):
            if getattr(self, name) < 1:
                raise ModelError(f"finetune {name} is {getattr(self, name)}; expected >= 1")
        if not self.lr > 0:
            raise ModelError(f"finetune lr is {self.lr}; expected > 0")


@dataclass(frozen=True)
class SparsityCoefficient:
    """The sparsity coefficient a fine-tuning run uses: ``term`` is its key in the SAE's
    ``get_coefficients()`` (``l1``, ``l0``), ``field`` its sae-lens config field; both None where
    the architecture has none (TopK: ``k`` sets the sparsity)."""

    term: str | None
    field: str | None
    value: float | None
    source: str


def sparsity_coefficient(
    base: LoadedSAE, requested: float | None, flag: str = "--l1", architecture: str | None = None
) -> SparsityCoefficient:
    """Map ``l1_coefficient`` / ``--l1`` onto ``base``'s own sparsity coefficient.

    Given (``requested``): it becomes the architecture's one coefficient (``l1_coefficient`` for
    standard/gated, ``l0_coefficient`` for jumprelu), and an architecture without one (topk,
    batchtopk, matching pursuit) is refused. Left out (None): :data:`DEFAULT_L1` for an L1 term;
    otherwise the value the base's ``cfg.json`` records in its training details, else
    sae-lens's default. ``flag`` names the option in messages. ``architecture``: the one ``base`` will be
    fine-tuned as, when not its loaded class's (a BatchTopK SAE loads as JumpReLU)."""
    sae, arch = base.sae, architecture or base.architecture
    terms = [] if arch in K_ARCHITECTURES else list(sae.get_coefficients())
    where = f"base SAE {base.path or '(in memory)'}"
    if not terms:
        if requested is not None:
            k = _base_k(base)
            how = f"k = {k} active latents sets its sparsity" if k is not None else "its loss has no sparsity term"
            raise ModelError(
                f"{where} is a {arch} SAE: sae-lens trains it with no sparsity coefficient ({how}), so "
                f"l1_coefficient / {flag} {requested:g} would be ignored; leave it out"
            )
        how = "k sets the sparsity" if arch in K_ARCHITECTURES else "no sparsity term"
        return SparsityCoefficient(None, None, None, f"{arch}: {how}")
    if len(terms) > 1:
        if requested is not None:
            raise ModelError(
                f"{where} is a {arch} SAE with several loss coefficients ({', '.join(terms)}); "
                f"l1_coefficient / {flag} cannot say which one; leave it out"
            )
        return SparsityCoefficient(None, None, None, f"{arch}: its own coefficients {', '.join(terms)}")
    term = terms[0]
    field = f"{term}_coefficient"
    if requested is not None:
        return SparsityCoefficient(term, field, float(requested), "l1_coefficient / --l1")
    if term == "l1":
        return SparsityCoefficient(term, field, DEFAULT_L1, "the paper's default")
    recorded = _recorded_training_detail(base, field)
    if isinstance(recorded, (int, float)) and not isinstance(recorded, bool):
        return SparsityCoefficient(term, field, float(recorded), "the base SAE's cfg.json training details")
    current = sae.get_coefficients()[term]
    return SparsityCoefficient(term, field, float(getattr(current, "value", current)), "sae-lens's default")


def _recorded_training_detail(base: LoadedSAE, field: str) -> Any:
    """``metadata.training_architecture_details[field]`` as the base's ``cfg.json`` has it (a
    loaded ``*TrainingSAE`` overwrites its in-memory copy with sae-lens's defaults)."""
    details = recorded_metadata(base.path, "training_architecture_details")
    return details.get(field) if isinstance(details, dict) else None


@dataclass
class FinetuneResult:
    sae: Any  # the trained sae_lens TrainingSAE
    input_scale: float | None  # expected_average's factor (None otherwise)
    history: list[dict[str, float]]
    sparsity: Any  # log10 firing frequency over the last epoch, [d_sae]
    steps: int
    provenance: dict[str, Any] = field(default_factory=dict)


@dataclass
class _State:
    """Everything that changes during training besides the weights and the optimiser."""

    step: int = 0
    epoch: int = 0
    batch: int = 0  # batches done in the current epoch
    history: list[dict[str, float]] = field(default_factory=list)


def tensor_sha256(*tensors: torch.Tensor) -> str:
    """Content hash of tensors' raw bytes (bit-identity check of the frozen decoder)."""
    import torch

    digest = hashlib.sha256()
    for t in tensors:
        digest.update(t.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


# --------------------------------------------------------------------------------------------
# Setup
# --------------------------------------------------------------------------------------------
def prepare_sae(base: LoadedSAE, config: FinetuneConfig, sparsity: SparsityCoefficient | None = None) -> list[str]:
    """Freeze the mode's parameters (:data:`MODES`), set the normalisation mode and the sparsity
    coefficient (in the config, so the saved training details say what was used); return the
    names of trained parameters."""
    sparsity = sparsity or sparsity_coefficient(base, config.l1_coefficient)

    sae = base.sae
    if config.normalization == "l2" and hasattr(sae.cfg, "k"):
        raise ModelError(
            f"normalization l2 (SAELens constant_norm_rescale) is not supported by sae-lens for training "
            f"{sae.cfg.architecture()} SAEs (its auxiliary loss would mix spaces); expected --normalization "
            "none or expected_average"
        )
    current, target = sae.cfg.normalize_activations, NORMALIZATIONS[config.normalization]
    if current not in ("none", target):
        raise ModelError(
            f"base SAE {base.path}: normalize_activations is {current!r}; stage 2 starts from an SAE "
            f"that takes raw inputs ('none') or already uses {target!r}"
        )
    if base.input_scale is not None:
        raise ModelError(
            f"base SAE {base.path} records an input scale (activation_scaler.json); fold it into the "
            "weights before fine-tuning, or start from an SAE that takes raw inputs"
        )
    set_normalization(sae, target)
    if sparsity.field is not None and hasattr(sae.cfg, sparsity.field):
        setattr(sae.cfg, sparsity.field, sparsity.value)
    frozen = MODES[config.mode]
    for name in frozen:
        getattr(sae, name).requires_grad_(False)
    trained = [n for n, p in sae.named_parameters() if n not in frozen]
    for name in trained:
        getattr(sae, name).requires_grad_(True)
    return trained


def recorded_metadata(path: Path | str | None, key: str) -> Any:
    """``metadata[key]`` as an SAE directory's ``cfg.json`` has it (None when absent or unreadable)."""
    if path is None:
        return None
    cfg = read_optional_json(Path(path) / "cfg.json")
    meta = cfg.get("metadata") if isinstance(cfg, dict) else None
    return meta.get(key) if isinstance(meta, dict) else None


def base_training_architecture(base: LoadedSAE) -> str:
    """The architecture ``base`` was trained as: sae-lens records it in ``cfg.json`` metadata
    (``training_architecture``; a BatchTopK SAE loads as JumpReLU), else its loaded class's."""
    recorded = recorded_metadata(base.path, "training_architecture")
    return recorded if recorded in ARCHITECTURES else base.architecture


def _base_k(base: LoadedSAE) -> float | None:
    k = getattr(base.sae.cfg, "k", None)
    return k if k is not None else _recorded_training_detail(base, "k")


def starting_sae(
    base: LoadedSAE, config: FinetuneConfig, store: ActivationStore, scale: float | None, device: str
) -> LoadedSAE:
    """What fine-tuning starts from: ``base`` itself when its architecture and ``k`` are kept (not
    ``scratch``); otherwise a fresh sae-lens training SAE of the chosen architecture and the base's
    width, carrying the base's weights (or, for ``scratch``, its own seeded initialisation with
    ``b_dec`` at the data mean). ``path`` is None for a rebuilt SAE."""
    import torch

    architecture = config.architecture or base_training_architecture(base)
    if config.k is not None and architecture not in K_ARCHITECTURES:
        raise ModelError(
            f"k / --k {config.k:g} is the number of active latents of a topk / batchtopk SAE; the "
            f"{architecture} SAE fine-tuned from {base.path or 'the base'} would ignore it: leave it out "
            "or pass --architecture topk / batchtopk"
        )
    keep_k = config.k is None or config.k == getattr(base.sae.cfg, "k", None)
    if config.mode != "scratch" and architecture == base.architecture and keep_k:
        return base
    k = config.k if config.k is not None else (_base_k(base) if architecture in K_ARCHITECTURES else None)
    cfg = base.sae.cfg
    torch.manual_seed(config.seed)
    sae = new_training_sae(architecture, cfg.d_in, cfg.d_sae, device, cfg.normalize_activations, k=k)
    with torch.no_grad():
        if config.mode == "scratch":
            mean, _ = store.mean_and_norm(config.scale_estimate_rows)
            sae.b_dec.copy_(torch.as_tensor(mean * (scale or 1.0), dtype=sae.b_dec.dtype))
        else:
            _copy_shared_weights(base.sae, sae)
    return type(base)(sae, None, base.input_scale)


def _copy_shared_weights(source: Any, target: Any) -> None:
    """The parameters both SAEs have (same name and shape); a JumpReLU threshold seeds a BatchTopK one."""
    import torch

    theirs, ours = source.state_dict(), target.state_dict()
    shared = {n: t for n, t in theirs.items() if n in ours and ours[n].shape == t.shape}
    target.load_state_dict(shared, strict=False)
    if "topk_threshold" in ours and "threshold" in theirs:
        target.topk_threshold = torch.as_tensor(
            float(theirs["threshold"].float().mean()),
            dtype=target.topk_threshold.dtype,
            device=target.topk_threshold.device,
        )


def _adam(params: list[torch.Tensor], config: FinetuneConfig) -> torch.optim.Optimizer:
    """Adam, fused where torch has a fused kernel for the device (the same update as the
    per-tensor loop sae-lens's trainer uses, in fewer kernel launches)."""
    import torch

    betas = (config.adam_beta1, config.adam_beta2)
    try:
        return torch.optim.Adam(params, lr=config.lr, betas=betas, fused=True)
    except (RuntimeError, ValueError):  # a device or dtype without the fused kernel
        return torch.optim.Adam(params, lr=config.lr, betas=betas)


def _input_scale(store: ActivationStore, config: FinetuneConfig) -> float | None:
    if config.normalization != "expected_average":
        return None
    _, mean_norm = store.mean_and_norm(config.scale_estimate_rows)
    return store.d_model**0.5 / mean_norm


class _Trainer:
    """The loop's state: optimiser, counters on the device, checkpoint I/O."""

    def __init__(self, base: LoadedSAE, store: ActivationStore, config: FinetuneConfig, device: str):
        import torch
        from sae_lens.training.activation_scaler import ActivationScaler

        self.store, self.config, self.device = store, config, device
        self.base_record = sae_provenance(base)
        self.scale = _input_scale(store, config)
        base.sae.to(device)
        self.base = starting_sae(base, config, store, self.scale, device)
        self.sae = self.base.sae.to(device)
        self.coefficient = sparsity_coefficient(self.base, config.l1_coefficient)
        self.trained = prepare_sae(self.base, config, self.coefficient)
        self.frozen = MODES[config.mode]
        self.params = [getattr(self.sae, n) for n in self.trained]
        self.optimizer = _adam(self.params, config)
        self.scaler = ActivationScaler(scaling_factor=self.scale)
        self.coefficients = self._coefficients()
        d_sae = self.sae.cfg.d_sae
        self.counters = {
            "fired": torch.zeros(d_sae, device=device),  # firings in the current epoch
            "last_epoch_fired": torch.zeros(d_sae, device=device),
            "since_fired": torch.zeros(d_sae, device=device),  # steps since each feature fired
            "window": torch.zeros(4, device=device, dtype=torch.float64),  # mse, l0, loss, batches
        }
        self.decoder_sha256 = tensor_sha256(*(getattr(self.sae, n) for n in self.frozen))
        self.store_record = store.fingerprint()
        self._identity: dict[str, Any] | None = None
        self.state = _State()
        self.batches_per_epoch = math.ceil(store.n_rows / config.batch_size)
        if config.amp and not device.startswith("cuda"):
            raise ModelError(
                f"finetune amp (bf16 autocast, --amp) needs a CUDA device; this run is on {device!r}, "
                "where it would be ignored: leave it out or pass --no-amp"
            )
        use_amp = config.amp if config.amp is not None else device.startswith("cuda")
        self.autocast = (
            torch.autocast("cuda", dtype=torch.bfloat16) if use_amp and device.startswith("cuda") else nullcontext()
        )

    def _coefficients(self) -> dict[str, float]:
        """The architecture's loss coefficients; its sparsity term takes the resolved value."""
        coeffs = {}
        for name, value in self.sae.get_coefficients().items():
            coeffs[name] = float(value.value if hasattr(value, "value") else value)
        if self.coefficient.term is not None:
            coeffs[self.coefficient.term] = self.coefficient.value
        return coeffs

    # ---- one step ---------------------------------------------------------------------------
    def step(self, batch: torch.Tensor) -> None:
        import torch
        from sae_lens.saes.sae import TrainStepInput

        c = self.counters
        dead = c["since_fired"] > self.config.dead_feature_window
        with self.autocast:
            out = self.sae.training_forward_pass(
                TrainStepInput(
                    sae_in=self.scaler(batch.to(self.device, non_blocking=True)),
                    coefficients=self.coefficients,
                    dead_neuron_mask=dead,
                    n_training_steps=self.state.step,
                    is_logging_step=False,
                )
            )
        out.loss.backward()
        if self.config.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.params, self.config.max_grad_norm)
        self.optimizer.step()
        self.sae.post_optimizer_step()  # sae-lens's constraints (a JumpReLU threshold stays >= 0)
        self.optimizer.zero_grad(set_to_none=True)
        with torch.no_grad():  # device-side bookkeeping only: no host sync per step
            fired = out.feature_acts > 0
            c["fired"] += fired.sum(0)
            c["since_fired"] += 1
            c["since_fired"].masked_fill_(fired.any(0), 0)
            c["window"] += torch.stack(
                [
                    out.losses["mse_loss"].detach().double(),
                    fired.sum(-1).double().mean(),
                    out.loss.detach().double(),
                    torch.ones((), device=self.device, dtype=torch.float64),
                ]
            )
        self.state.step += 1
        self.state.batch += 1

    def log_window(self) -> dict[str, float] | None:
        """Close the current logging window: append its means to the history (one host sync)."""
        mse, l0, loss, n = self.counters["window"].tolist()
        if n == 0:
            return None
        entry = {"step": self.state.step, "epoch": self.state.epoch, "mse": mse / n, "l0": l0 / n, "loss": loss / n}
        self.state.history.append(entry)
        self.counters["window"].zero_()
        return entry

    def end_epoch(self) -> None:
        self.state.epoch += 1
        self.state.batch = 0
        self.counters["last_epoch_fired"].copy_(self.counters["fired"])
        self.counters["fired"].zero_()

    def sparsity(self) -> torch.Tensor:
        """log10 firing frequency over the last finished epoch (sae-lens's sparsity file)."""
        import torch

        return torch.log10(self.counters["last_epoch_fired"].cpu() / self.store.n_rows + 1e-10)

    def check_decoder(self) -> None:
        now = tensor_sha256(*(getattr(self.sae, n) for n in self.frozen))
        if now != self.decoder_sha256:
            raise AssertionError(
                f"frozen {', '.join(self.frozen)} changed during fine-tuning ({self.decoder_sha256[:12]} -> {now[:12]})"
            )

    # ---- checkpoints ------------------------------------------------------------------------
    def identity(self) -> dict[str, Any]:
        """What a checkpoint must agree with to be resumed (computed once: it hashes files)."""
        if self._identity is None:
            fixed = {k: v for k, v in asdict(self.config).items() if k not in RESUMABLE_CHANGES}
            # paths are left out: a moved store or SAE is still the same content
            base = {k: v for k, v in self.base_record.items() if k != "path"}
            store = {k: v for k, v in self.store_record.items() if k != "path"}
            self._identity = json.loads(
                json.dumps({"config": fixed, "base_sae": base, "store": store, "decoder_sha256": self.decoder_sha256})
            )
        return self._identity

    def save_checkpoint(self, directory: Path) -> None:
        import torch
        from safetensors.torch import save_file

        name = f"step_{self.state.step:09d}"
        opt = self.optimizer.state_dict()
        optim_tensors = {
            f"{self.trained[i]}.{k}": v.detach().cpu().contiguous().clone()
            for i, st in opt["state"].items()
            for k, v in st.items()
        }
        with atomic_dir(directory / name) as tmp:
            save_file(
                {n: getattr(self.sae, n).detach().cpu().contiguous() for n in self.trained}, tmp / "trained.safetensors"
            )
            save_file(optim_tensors, tmp / "optimizer.safetensors")
            save_file(
                {k: v.detach().cpu().contiguous() for k, v in self.counters.items()}, tmp / "counters.safetensors"
            )
            save_file(
                {n: b.detach().cpu().contiguous().clone() for n, b in self.sae.named_buffers()}
                or {"none": torch.zeros(0)},
                tmp / "buffers.safetensors",
            )  # e.g. a BatchTopK threshold
            write_json_atomic(
                tmp / "state.json",
                {
                    "format": CHECKPOINT_FORMAT,
                    **asdict(self.state),
                    "input_scale": self.scale,
                    "param_groups": opt["param_groups"],
                    "identity": self.identity(),
                },
            )
        write_json_atomic(directory / "latest.json", {"checkpoint": name, "step": self.state.step})
        for old in directory.glob("step_*"):
            if old.name != name:
                shutil.rmtree(old, ignore_errors=True)

    def load_checkpoint(self, directory: Path) -> bool:
        """Resume from ``directory``'s latest checkpoint; False when there is none."""
        import torch
        from safetensors.torch import load_file

        pointer = directory / "latest.json"
        if not pointer.is_file():
            return False
        ckpt = directory / read_json_object(pointer)["checkpoint"]
        state = read_json_object(ckpt / "state.json")
        self._check_identity(ckpt, state)
        trained = load_file(ckpt / "trained.safetensors", device=self.device)
        with torch.no_grad():
            for n in self.trained:
                getattr(self.sae, n).copy_(trained[n])
        tensors = load_file(ckpt / "optimizer.safetensors", device=self.device)
        per_param: dict[int, dict[str, torch.Tensor]] = {}
        for key, value in tensors.items():
            name, _, slot = key.rpartition(".")
            per_param.setdefault(self.trained.index(name), {})[slot] = value
        self.optimizer.load_state_dict({"state": per_param, "param_groups": state["param_groups"]})
        for k, v in load_file(ckpt / "counters.safetensors", device=self.device).items():
            self.counters[k].copy_(v)
        buffers = dict(self.sae.named_buffers())
        for name, value in load_file(ckpt / "buffers.safetensors", device=self.device).items():
            if name in buffers:
                setattr(self.sae, name, value.to(buffers[name].dtype))
        self.scale = state["input_scale"]
        self.scaler.scaling_factor = self.scale
        self.state = _State(state["step"], state["epoch"], state["batch"], state["history"])
        return True

    def _check_identity(self, ckpt: Path, state: dict[str, Any]) -> None:
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ModelError(f"{ckpt / 'state.json'}: format {state.get('format')!r}; expected {CHECKPOINT_FORMAT!r}")
        saved, now = state["identity"], self.identity()
        for key in now:
            if saved.get(key) != now[key]:
                raise ModelError(
                    f"{ckpt}: checkpoint was made with a different {key} ({_diff(saved.get(key), now[key])}); "
                    "remove the checkpoint directory or pass --no-resume to start over"
                )


def _diff(old: Any, new: Any) -> str:
    if isinstance(old, dict) and isinstance(new, dict):
        keys = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        return ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in keys[:3])
    return f"{old!r} -> {new!r}"


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------
StepCallback = Callable[[int, dict[str, float] | None], object]


def finetune_encoder(
    base: LoadedSAE,
    store: ActivationStore,
    config: FinetuneConfig = FinetuneConfig(),
    *,
    checkpoint_dir: Path | str | None = None,
    resume: bool = True,
    quiet: bool = False,
    callback: StepCallback | None = None,
) -> FinetuneResult:
    """Fine-tune ``base``'s encoder in place on ``store``; return the trained SAE and its logs.

    With ``checkpoint_dir``, checkpoints are written every ``checkpoint_every`` steps and at each
    epoch end, and (``resume``) a run restarts from the latest one, producing the same weights
    as an uninterrupted run. ``callback(step, log_entry_or_None)`` runs after every step."""
    from tqdm.auto import tqdm

    config.validate()
    store.require_rows()
    base.require_store_width(store)
    trainer = _Trainer(base, store, config, resolve_device(config.device))
    ckpt_dir = Path(checkpoint_dir) if checkpoint_dir is not None else None
    if ckpt_dir is not None and not resume:
        shutil.rmtree(ckpt_dir, ignore_errors=True)
    if ckpt_dir is not None and resume:
        trainer.load_checkpoint(ckpt_dir)
    total = config.epochs * trainer.batches_per_epoch
    with tqdm(
        total=total, initial=min(trainer.state.step, total), desc="finetune SAE encoder", unit="batch", disable=quiet
    ) as bar:
        while trainer.state.epoch < config.epochs:
            _run_epoch(trainer, ckpt_dir, bar, callback)
    trainer.check_decoder()
    if ckpt_dir is not None and not config.keep_checkpoints:
        shutil.rmtree(ckpt_dir, ignore_errors=True)
    record = {
        "stage": "finetune",
        "config": asdict(config),
        "mode": config.mode,
        "architecture": trainer.sae.cfg.architecture(),
        "k": getattr(trainer.sae.cfg, "k", None),
        "frozen": list(trainer.frozen),
        "base_sae": trainer.base_record,
        "store": trainer.store_record,
        "decoder_sha256": trainer.decoder_sha256,
        "input_scale": trainer.scale,
        "sparsity_coefficient": asdict(trainer.coefficient),
    }
    return FinetuneResult(
        trainer.sae, trainer.scale, trainer.state.history, trainer.sparsity(), trainer.state.step, record
    )


def _run_epoch(trainer: _Trainer, ckpt_dir: Path | None, bar: Any, callback: StepCallback | None) -> None:
    config, state = trainer.config, trainer.state
    batches = trainer.store.iter_batches(
        config.batch_size,
        seed=config.seed,
        epoch=state.epoch,
        start_batch=state.batch,
        buffer_rows=config.buffer_rows,
        device=trainer.device,
    )
    for batch in batches:
        trainer.step(batch)
        entry = trainer.log_window() if state.step % config.log_every == 0 else None
        if entry:
            bar.set_postfix(mse=f"{entry['mse']:.4g}", l0=f"{entry['l0']:.1f}", epoch=state.epoch)
        bar.update(1)
        if ckpt_dir is not None and config.checkpoint_every and state.step % config.checkpoint_every == 0:
            trainer.save_checkpoint(ckpt_dir)
        if callback is not None:
            callback(state.step, entry)
    trainer.log_window()
    trainer.end_epoch()
    if ckpt_dir is not None:
        trainer.save_checkpoint(ckpt_dir)


def finetune(
    sae_dir: Path | str,
    acts: Path | str,
    out: Path | str,
    config: FinetuneConfig = FinetuneConfig(),
    *,
    checkpoint_dir: Path | str | None = None,
    resume: bool = True,
    quiet: bool = False,
    command: str | None = None,
) -> FinetuneResult:
    """Load the base SAE directory, fine-tune it on the store ``acts`` (``config.mode``), save a
    SAELens directory at ``out`` (checkpoints in ``out``'s sibling ``<name>.checkpoints`` by
    default). The provenance holds ``command`` (the command line, when given) and the store's own
    provenance (the demo files' digests)."""
    config.validate()
    out = Path(out)
    base = load_sae(sae_dir, training=True)
    with ActivationStore(acts) as store:
        store.require_rows()
        base.require_store_width(store)
        ckpt = Path(checkpoint_dir) if checkpoint_dir is not None else out.with_name(out.name + ".checkpoints")
        result = finetune_encoder(base, store, config, checkpoint_dir=ckpt, resume=resume, quiet=quiet)
        record = provenance(
            seed=config.seed,
            steps=result.steps,
            history=result.history,
            command=command,
            store_provenance=store.attrs.get("provenance"),
            **result.provenance,
        )
        save_sae(
            result.sae, out, sparsity=result.sparsity, input_scale=result.input_scale, provenance=record, store=store
        )
    return result
