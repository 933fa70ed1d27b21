"""Build a model directory with the Python code it ships (config.json ``auto_map``), as OpenVLA's
checkpoints must be: configuration_prismatic.OpenVLAConfig, modeling_prismatic.OpenVLAForActionPrediction
and (preprocessor_config.json) processing_prismatic.PrismaticProcessor.

Reached only through ``load_adapter(path, trust_remote_code=True)`` (``--trust-remote-code``).
Every load is ``local_files_only`` and safetensors-only. The keyword arguments passed into
transformers are the ones every version from 4.40.1 to 5.27 accepts (no ``torch_dtype`` /
``dtype``: renamed between them), so the model loads in transformers' default dtype.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from interp.adapters.openvla import OpenVLAAdapter
from interp.protocol import VLAAdapter
from vla_steer.errors import ModelError

#: The auto classes an ``auto_map`` may name for the model, in the order they are looked for.
MODEL_AUTO_CLASSES = ("AutoModelForVision2Seq", "AutoModelForImageTextToText", "AutoModelForCausalLM")
#: What a load can raise when the shipped code does not fit this environment (ImportError: a package
#: it imports, e.g. timm, is missing; AttributeError / TypeError: an API it calls changed).
LOAD_ERRORS = (OSError, ValueError, RuntimeError, KeyError, ImportError, AttributeError, TypeError)


SAFETENSORS_FILES = ("model.safetensors", "model.safetensors.index.json")
#: The transformers release OpenVLA's remote code is written for (it pins it), and where the docs say
#: how to install that environment.
OPENVLA_TRANSFORMERS = "4.40.1"
OPENVLA_DOCS = "docs/real-checkpoints.md, section 'OpenVLA'"


def environment_hint() -> str:
    """What to do when OpenVLA's code fails here: a transformers other than the one it needs is installed."""
    import transformers

    if transformers.__version__ == OPENVLA_TRANSFORMERS:
        return ""
    return (
        f"; OpenVLA's code needs transformers=={OPENVLA_TRANSFORMERS} (with tokenizers 0.19.1, timm 0.9.10), "
        f"this environment has transformers {transformers.__version__}: install OpenVLA's environment "
        f"({OPENVLA_DOCS})"
    )


def hf_weights_file(path: Path) -> Path:
    for name in SAFETENSORS_FILES:
        if (path / name).is_file():
            return path / name
    pickled = [n for n in ("pytorch_model.bin", "pytorch_model.bin.index.json") if (path / n).is_file()]
    note = f" ({pickled[0]} is a pickle and is not loaded)" if pickled else ""
    raise ModelError(f"{path / SAFETENSORS_FILES[0]} is missing: no safetensors weights in {path}{note}")


def model_auto_map_entry(path: Path, config: dict[str, Any]) -> tuple[str, str]:
    """(auto class name, ``module.Class`` reference) of the model in config.json's ``auto_map``."""
    auto_map = config.get("auto_map")
    example = "{'AutoModelForVision2Seq': 'modeling_prismatic.OpenVLAForActionPrediction'}"
    if not isinstance(auto_map, dict):
        raise ModelError(
            f"{path / 'config.json'}: key 'auto_map' is {auto_map!r}; expected an object naming the "
            f"model class its code defines, e.g. {example}"
        )
    for name in MODEL_AUTO_CLASSES:
        if isinstance(auto_map.get(name), str):
            return name, auto_map[name]
    raise ModelError(
        f"{path / 'config.json'}: key 'auto_map' has {sorted(auto_map)}; expected one of "
        f"{', '.join(MODEL_AUTO_CLASSES)}, e.g. {example}"
    )


def model_class(path: Path, config: dict[str, Any], trust_remote_code: bool) -> Any:
    """The auto class config.json names, or the class its entry points to where this transformers
    has no such auto class (5.x dropped AutoModelForVision2Seq): resolved by the function the
    auto classes call themselves."""
    import transformers

    name, reference = model_auto_map_entry(path, config)
    auto = getattr(transformers, name, None)
    if auto is not None:
        return auto
    from transformers.dynamic_module_utils import get_class_from_dynamic_module

    if not trust_remote_code:  # importing the entry's module runs the directory's code
        raise ModelError(f"{path / 'config.json'}: its auto_map code runs only with --trust-remote-code")
    return get_class_from_dynamic_module(reference, str(path), local_files_only=True)


def load_remote_model(path: Path, config: dict[str, Any], trust_remote_code: bool) -> torch.nn.Module:
    hf_weights_file(path)  # safetensors or a one-line refusal, before any code runs
    return (
        model_class(path, config, trust_remote_code)
        .from_pretrained(path, use_safetensors=True, local_files_only=True, trust_remote_code=trust_remote_code)
        .eval()
    )


def pixel_values_from(image_processor: Any):
    """HxWx3 uint8 frame -> the processor's ``pixel_values`` tensor (OpenVLA's takes a PIL image)."""
    from PIL import Image

    def pixels(image: np.ndarray) -> torch.Tensor:
        frame = Image.fromarray(np.asarray(image, dtype=np.uint8))
        return torch.as_tensor(image_processor(frame, return_tensors="pt")["pixel_values"])

    return pixels


def check_unnorm_key(path: Path, config: dict[str, Any], unnorm_key: str | None) -> None:
    """A key that config.json's norm_stats lacks is refused before seven billion weights load."""
    stats = config.get("norm_stats")
    keys = sorted(stats) if isinstance(stats, dict) else []
    if unnorm_key is not None and unnorm_key not in keys:
        raise ModelError(
            f"--unnorm-key {unnorm_key!r}: {path / 'config.json'} key 'norm_stats' has {keys}; expected one of them"
        )


def load_openvla(
    path: Path, config: dict[str, Any], trust_remote_code: bool, unnorm_key: str | None = None
) -> VLAAdapter:
    """OpenVLAAdapter over the checkpoint's own model and processor (its tokenizer and image
    transform); ``unnorm_key`` picks the norm_stats entry (needed for acting when there are several).
    ``trust_remote_code`` is the user's flag, handed to transformers as given."""
    from transformers import AutoProcessor

    check_unnorm_key(path, config, unnorm_key)
    try:
        model = load_remote_model(path, config, trust_remote_code)
        processor = AutoProcessor.from_pretrained(path, local_files_only=True, trust_remote_code=trust_remote_code)
    except ModelError:
        raise
    except LOAD_ERRORS as err:
        raise ModelError(
            f"cannot build {path} with its remote code (config.json auto_map): "
            f"{type(err).__name__}: {' '.join(str(err).split())}{environment_hint()}"
        ) from err
    return OpenVLAAdapter(
        model, processor.tokenizer, unnorm_key=unnorm_key, image_processor=pixel_values_from(processor.image_processor)
    )
