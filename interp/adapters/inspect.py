"""Load an adapter from a local model directory and describe it (``vla-steer inspect --model MODEL``).

Directories are matched against :data:`ADAPTER_LOADERS` in order, fallbacks last. A new model
family registers here: add an entry (or call :func:`register_loader`) whose ``detect(path)``
recognises its directories and whose ``load(path)`` returns a :class:`VLAAdapter`. Nothing is
ever downloaded: every load is ``local_files_only``, weights must be safetensors (no pickles),
and remote code runs only when the caller passes ``trust_remote_code=True``.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from interp.adapters.hf_causal_lm import HFCausalLMAdapter
from interp.adapters.remote_code import OPENVLA_DOCS, OPENVLA_TRANSFORMERS, hf_weights_file, load_openvla
from interp.hf_compat import config_errors
from interp.models import SHIPPED_CHECKPOINTS, resolve_model
from interp.models.tiny_pi05.configuration import CONFIG_FILE as PI05_CONFIG
from interp.models.tiny_pi05.configuration import TinyPI05Config
from interp.models.tiny_vla.configuration import TinyVLAConfig
from interp.protocol import VLAAdapter
from vla_steer.errors import ModelError
from vla_steer.files import check_finite, check_safetensors, read_json_object, read_optional_json

#: The file whose presence marks a directory saved by the embedded tiny VLA.
TINY_VLA_MARKER = "vla_steer_tiny_vla.json"
#: The module that will hold the tiny VLA's adapter; it must define ``load(path) -> VLAAdapter``.
TINY_VLA_MODULE = "interp.adapters.tiny_vla"
TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "tokenizer.model")


@dataclass(frozen=True)
class AdapterLoader:
    """``detect(path)``: does this loader own the directory? ``load(path, **options)``: build the
    adapter (options, passed only when given: ``trust_remote_code``, ``unnorm_key``). Fallback
    loaders are tried after all others."""

    detect: Callable[[Path], bool]
    load: Callable[..., VLAAdapter]
    description: str
    fallback: bool = False


def read_config(path: Path) -> dict[str, Any]:
    """``path/config.json`` as a dict; ModelError naming the file when missing or malformed."""
    config_file = path / "config.json"
    return read_json_object(
        config_file, ModelError, missing=f"{config_file} is missing: a model directory needs config.json"
    )


def _config_field(path: Path, key: str) -> Any:
    config = read_optional_json(path / "config.json")  # the fallback loader reports a malformed file
    return config.get(key) if isinstance(config, dict) else None


def check_model_dir(path: str | Path) -> Path:
    """A model directory (or a shipped checkpoint's name) checked without building the model: a
    directory, its config a JSON object (a tiny model's checked field by field), every safetensors
    file's header whole (a truncated copy is refused). Returns the directory."""
    path = _model_directory(path)
    marker = read_optional_json(path / TINY_VLA_MARKER)
    kind = marker.get("kind") if isinstance(marker, dict) else None
    if kind == "tiny_pi05":
        TinyPI05Config.from_json(read_json_object(path / PI05_CONFIG, ModelError), str(path / PI05_CONFIG))
    elif kind == "tiny_vla":
        TinyVLAConfig.from_dict(read_config(path), str(path / "config.json"))
    elif (path / "config.json").exists() or _loader_for(path).fallback:  # another registered layout may need none
        read_config(path)
    for weights in sorted(path.glob("*.safetensors")):
        check_safetensors(weights, ModelError, "expected the model's weights (safetensors)")
    return path


def _model_directory(path: str | Path) -> Path:
    path = resolve_model(path)
    if not path.exists():
        raise ModelError(
            f"model directory not found: {path} (shipped checkpoints by name: {', '.join(SHIPPED_CHECKPOINTS)})"
        )
    if not path.is_dir():
        raise ModelError(f"{path} is not a directory; expected a model directory with config.json")
    return path


# ---- loaders --------------------------------------------------------------------------------
def _load_tiny_vla(path: Path, **options: Any) -> VLAAdapter:
    if importlib.util.find_spec(TINY_VLA_MODULE) is None:
        raise ModelError(f"{path} is a tiny-VLA directory ({TINY_VLA_MARKER}) but {TINY_VLA_MODULE} is not installed")
    return importlib.import_module(TINY_VLA_MODULE).load(path)


def _load_openvla(path: Path, trust_remote_code: bool = False, unnorm_key: str | None = None) -> VLAAdapter:
    if not trust_remote_code:
        raise ModelError(
            f"{path / 'config.json'} is an OpenVLA checkpoint (model_type 'openvla'): building it runs the Python "
            "code the directory ships (its auto_map), so pass --trust-remote-code (Python: trust_remote_code=True) "
            f"for a checkpoint you trust, in OpenVLA's environment (transformers {OPENVLA_TRANSFORMERS}, timm 0.9.10: "
            f"{OPENVLA_DOCS})"
        )
    return load_openvla(path, read_config(path), trust_remote_code, unnorm_key)


def _refuse_lerobot(path: Path, **options: Any) -> VLAAdapter:
    kind = _config_field(path, "type")
    cls = "PI05Adapter" if kind == "pi05" else "SmolVLAAdapter"
    raise ModelError(
        f"{path / 'config.json'} is a lerobot {kind} policy: build it with lerobot (Python >= 3.12) and wrap "
        f"the policy with interp.adapters.{cls}(policy, tokenizer)"
    )


def _load_hf_causal_lm(path: Path, trust_remote_code: bool = False) -> VLAAdapter:
    from transformers import AutoModelForCausalLM, AutoTokenizer
    from transformers.models.auto.modeling_auto import MODEL_FOR_CAUSAL_LM_MAPPING_NAMES

    model_type = read_config(path).get("model_type")
    if model_type not in MODEL_FOR_CAUSAL_LM_MAPPING_NAMES and not trust_remote_code:
        raise ModelError(
            f"{path / 'config.json'}: model_type {model_type!r} is not a causal LM transformers knows "
            "(expected e.g. 'llama', 'gemma', 'qwen2', 'gpt2')"
        )
    hf_weights_file(path)
    try:
        model = AutoModelForCausalLM.from_pretrained(
            path, local_files_only=True, use_safetensors=True, trust_remote_code=trust_remote_code
        )
        tokenizer = None
        if any((path / name).is_file() for name in TOKENIZER_FILES):
            tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True, trust_remote_code=trust_remote_code)
    except config_errors() as err:
        raise ModelError(f"cannot load the model in {path}: {err}") from err
    check_finite(model.state_dict(), hf_weights_file(path), ModelError)
    return HFCausalLMAdapter(model.eval(), tokenizer)


# Registry of directory loaders, tried in order (fallbacks last). The tiny VLA's entry is already
# here: it dispatches to TINY_VLA_MODULE.load(path) once that module exists.
ADAPTER_LOADERS: dict[str, AdapterLoader] = {
    "tiny_vla": AdapterLoader(
        lambda p: (p / TINY_VLA_MARKER).is_file(), _load_tiny_vla, f"directories holding {TINY_VLA_MARKER}"
    ),
    "openvla": AdapterLoader(
        lambda p: _config_field(p, "model_type") == "openvla",
        _load_openvla,
        "OpenVLA checkpoints (their remote code, with trust_remote_code only)",
    ),
    "lerobot": AdapterLoader(
        lambda p: _config_field(p, "type") in ("pi05", "smolvla"), _refuse_lerobot, "lerobot policies (explains)"
    ),
    "hf_causal_lm": AdapterLoader(
        lambda p: True, _load_hf_causal_lm, "HF causal LM directories (config.json + safetensors)", fallback=True
    ),
}


@dataclass(frozen=True)
class LoadOptions:
    """:func:`load_adapter`'s options, carried to worker processes (``--trust-remote-code``,
    ``--unnorm-key``, ``--device``: where the policy runs, see ``interp.adapters.loader``)."""

    trust_remote_code: bool = False
    unnorm_key: str | None = None
    device: str = "cpu"


def register_loader(name: str, loader: AdapterLoader) -> None:
    """Add or replace a loader; non-fallback loaders are tried before the HF fallback."""
    ADAPTER_LOADERS[name] = loader


def load_adapter(path: str | Path, trust_remote_code: bool = False, unnorm_key: str | None = None) -> VLAAdapter:
    """Build the adapter for a local model directory, or a shipped checkpoint by name
    (``tiny-vla-default``, ``base-lm``; see ``vla-steer models``). Never downloads.
    ``unnorm_key``: which dataset's action statistics an OpenVLA checkpoint un-normalises with."""
    path = _model_directory(path)
    loader = _loader_for(path)
    if unnorm_key is not None and loader is not ADAPTER_LOADERS.get("openvla"):
        raise ModelError(
            f"--unnorm-key {unnorm_key!r}: {path} is not an OpenVLA checkpoint (config.json "
            f"model_type {_config_field(path, 'model_type')!r}); only OpenVLA's norm_stats are keyed"
        )
    # Only the options given reach the loader, so loaders registered with ``load(path)`` keep working.
    options = {"trust_remote_code": trust_remote_code, "unnorm_key": unnorm_key}
    return loader.load(path, **{name: value for name, value in options.items() if value})


def _loader_for(path: Path) -> AdapterLoader:
    """The registered loader that owns the directory ``path`` (fallbacks tried last)."""
    ordered = sorted(ADAPTER_LOADERS.values(), key=lambda loader: loader.fallback)
    return next(loader for loader in ordered if loader.detect(path))


# ---- description ----------------------------------------------------------------------------
def _action_line(adapter: VLAAdapter) -> str:
    ids = adapter.action_token_ids()
    if not ids:
        return "action tokens   none"
    low, high = min(ids), max(ids)
    return (
        f"action tokens   {len(ids)}, ids {low}..{high} "
        f"({adapter.describe_token(low)} .. {adapter.describe_token(high)}; OpenVLA's order: the last id is bin 0)"
    )


def _group_lines(adapter: VLAAdapter) -> list[str]:
    lines, paths = [], adapter.module_paths()
    for name, group in adapter.layer_groups.items():
        default = " (default)" if name == adapter.default_group else ""
        lines.append(
            f"layer group     {name}{default}: {group.n_layers} layers, d_model {group.d_model}, d_ffn {group.d_ffn}"
        )
        for key, value in paths.items():
            owner, _, part = key.partition(".")
            if owner == name and part:
                lines.append(f"  {part:<12}  {value}")
    return lines


def describe_adapter(adapter: VLAAdapter) -> str:
    """A human-readable summary of an adapter's structure and resolved paths."""
    d_vocab, d_model = adapter.unembedding().shape
    tokenizer = adapter.tokenizer
    tok = f"tokenizer {len(tokenizer)} tokens" if tokenizer is not None else "no tokenizer"
    paths = adapter.module_paths()
    lines = [
        f"model           {type(adapter.module).__name__} (adapter {adapter.name})",
        f"vocabulary      {adapter.vocab_size} ids (unembedding {d_vocab} x {d_model}; {tok})",
        _action_line(adapter),
        *_group_lines(adapter),
        f"decoder         {paths['decoder']}",
        f"input embedding {paths['input_embedding']}",
        f"unembedding     {paths['unembedding']}",
    ]
    return "\n".join(lines)


def inspect_model(
    model: str | Path | VLAAdapter, trust_remote_code: bool = False, unnorm_key: str | None = None
) -> str:
    """The text ``vla-steer inspect --model MODEL`` prints, for a directory or an adapter."""
    if isinstance(model, VLAAdapter):
        return describe_adapter(model)
    adapter = load_adapter(model, trust_remote_code=trust_remote_code, unnorm_key=unnorm_key)
    return f"source          {resolve_model(model)}\n" + describe_adapter(adapter)
