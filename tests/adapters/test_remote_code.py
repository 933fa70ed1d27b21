"""`--trust-remote-code`: an OpenVLA-shaped checkpoint directory whose config.json ``auto_map`` names
configuration / modeling / processing files written here (OpenVLA's file and class names), built by
transformers' own remote-code loader and wrapped in OpenVLAAdapter; without the flag, one line."""

from __future__ import annotations

import inspect
import json
import shutil
import textwrap
from pathlib import Path

import numpy as np
import pytest
from safetensors.torch import save_file

from interp.adapters import OpenVLAAdapter
from interp.adapters.inspect import load_adapter
from interp.adapters.sanity import INSTRUCTIONS
from steering.cli import main
from vla_steer.errors import ModelError

NORM_STATS = {
    "libero_spatial": {"action": {"q01": [-0.5] * 6 + [0.0], "q99": [0.5] * 6 + [1.0], "mask": [True] * 6 + [False]}},
    "bridge_orig": {"action": {"q01": [-0.1] * 7, "q99": [0.2] * 7, "mask": [True] * 7}},
}
AUTO_MAP = {
    "AutoConfig": "configuration_prismatic.OpenVLAConfig",
    "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction",
}
PREPROCESSOR_AUTO_MAP = {
    "AutoImageProcessor": "processing_prismatic.PrismaticImageProcessor",
    "AutoProcessor": "processing_prismatic.PrismaticProcessor",
}
IMAGE_SIZE = 32

CONFIGURATION = """
from transformers import PretrainedConfig


class OpenVLAConfig(PretrainedConfig):
    model_type = "openvla"

    def __init__(self, text_config=None, norm_stats=None, **kwargs):
        self.text_config = text_config or {}
        self.norm_stats = norm_stats
        super().__init__(**kwargs)
"""

# The stand-in's modules in OpenVLA's attribute layout; the backbone is the conftest's PatchBackbone
# (its source is appended), so the checkpoint's weights are the stand-in's state dict.
MODELING = """
import torch
from torch import nn
from transformers import LlamaConfig, LlamaForCausalLM, PreTrainedModel

from .configuration_prismatic import OpenVLAConfig


class OpenVLAForActionPrediction(PreTrainedModel):
    config_class = OpenVLAConfig

    def __init__(self, config):
        super().__init__(config)
        self.vision_backbone = PatchBackbone()
        self.projector = nn.Linear(24, config.text_config["hidden_size"])
        self.language_model = LlamaForCausalLM(LlamaConfig(**config.text_config))
        self.post_init()
"""

# OpenVLA's processor pair: an image processor taking PIL images (resize, then (x - 0.5) / 0.5) and
# a ProcessorMixin holding it beside the tokenizer.
PROCESSING = """
import numpy as np
from transformers import BatchFeature
from transformers.image_processing_utils import ImageProcessingMixin
from transformers.processing_utils import ProcessorMixin


class PrismaticImageProcessor(ImageProcessingMixin):
    model_input_names = ["pixel_values"]

    def __init__(self, image_size=224, **kwargs):
        super().__init__(**kwargs)
        self.image_size = image_size

    def __call__(self, images, return_tensors=None, **_):
        images = images if isinstance(images, list) else [images]
        size = (self.image_size, self.image_size)
        arrays = [np.asarray(image.convert("RGB").resize(size), dtype=np.float32) / 255.0 for image in images]
        pixels = (np.stack(arrays).transpose(0, 3, 1, 2) - 0.5) / 0.5
        return BatchFeature(data={"pixel_values": pixels}, tensor_type=return_tensors)


class PrismaticProcessor(ProcessorMixin):
    attributes = ["image_processor", "tokenizer"]
    image_processor_class = "AutoImageProcessor"
    tokenizer_class = "AutoTokenizer"

    def __init__(self, image_processor=None, tokenizer=None):
        super().__init__(image_processor, tokenizer)
"""


@pytest.fixture(scope="module")
def tokenizer(make_tokenizer):
    return make_tokenizer(32000, extra_words=tuple(" ".join(INSTRUCTIONS).split()))


@pytest.fixture(scope="module")
def stand_in(make_openvla):
    return make_openvla()


def _write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=1))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, stand_in, tokenizer, patch_backbone_class) -> Path:
    """A checkpoint directory laid out as OpenVLA's: config.json with auto_map and norm_stats, the
    three code files, preprocessor_config.json, the tokenizer, safetensors weights."""
    root = tmp_path_factory.mktemp("openvla_remote")
    (root / "configuration_prismatic.py").write_text(CONFIGURATION)
    backbone = textwrap.dedent(inspect.getsource(patch_backbone_class))
    (root / "modeling_prismatic.py").write_text(MODELING + "\n\n" + backbone)
    (root / "processing_prismatic.py").write_text(PROCESSING)
    text_config = stand_in.language_model.config.to_dict()
    _write_json(
        root / "config.json",
        {
            "model_type": "openvla",
            "auto_map": AUTO_MAP,
            "architectures": ["OpenVLAForActionPrediction"],
            "text_config": text_config,
            "norm_stats": NORM_STATS,
        },
    )
    _write_json(
        root / "preprocessor_config.json",
        {
            "auto_map": PREPROCESSOR_AUTO_MAP,
            "image_size": IMAGE_SIZE,
            "image_processor_type": "PrismaticImageProcessor",
            "processor_class": "PrismaticProcessor",
        },
    )
    tokenizer.save_pretrained(root)
    weights = {name: tensor.contiguous() for name, tensor in stand_in.state_dict().items()}
    save_file(weights, root / "model.safetensors", metadata={"format": "pt"})
    return root


@pytest.fixture(scope="module")
def buildable(checkpoint) -> Path:
    """The checkpoint, if this environment can build its processor: transformers 5.5 refuses an
    AutoImageProcessor without torchvision (which OpenVLA's environment has, for timm, and the 5.5.4
    profile does not), and 5.27 an image processor class without ``valid_kwargs`` (OpenVLA's
    processing_prismatic.py, written for 4.40, has none)."""
    from transformers import AutoProcessor

    try:
        AutoProcessor.from_pretrained(checkpoint, local_files_only=True, trust_remote_code=True)
    except ImportError as err:
        if "orchvision" not in str(err):
            raise
        pytest.skip(f"this transformers needs torchvision for AutoImageProcessor: {str(err).strip()[:80]}")
    except AttributeError as err:  # 5.27: image processor classes must declare valid_kwargs, OpenVLA's do not
        if "valid_kwargs" not in str(err):
            raise
        pytest.skip(f"this transformers needs valid_kwargs on the image processor class: {err}")
    return checkpoint


@pytest.fixture(scope="module")
def remote(buildable) -> OpenVLAAdapter:
    return load_adapter(buildable, trust_remote_code=True, unnorm_key="libero_spatial")


def _exit_code(argv: list[str]) -> int:
    with pytest.raises(SystemExit) as done:
        main(argv)
    return int(done.value.code or 0)


def test_the_directory_is_refused_without_the_flag_in_one_line(checkpoint, capsys) -> None:
    assert _exit_code(["inspect", "--sanity", str(checkpoint)]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith(f"error: {checkpoint / 'config.json'} is an OpenVLA")
    assert "--trust-remote-code" in err


def test_transformers_builds_it_from_the_code_in_the_directory(remote, checkpoint, stand_in) -> None:
    module = remote.module
    assert type(module).__name__ == "OpenVLAForActionPrediction"
    assert type(module).__module__.startswith("transformers_modules.")  # imported by the remote-code loader
    assert Path(inspect.getfile(type(module))).read_text() == (checkpoint / "modeling_prismatic.py").read_text()
    for name, tensor in stand_in.state_dict().items():
        assert module.state_dict()[name].equal(tensor), name
    assert remote.norm_stats.q99.tolist() == NORM_STATS["libero_spatial"]["action"]["q99"]


def test_it_acts_as_the_stand_in_does_through_the_checkpoints_processor(remote, stand_in, tokenizer) -> None:
    import torch

    def by_hand(image: np.ndarray) -> torch.Tensor:  # the processor's transform at 32 x 32, in numpy
        return torch.from_numpy((image.astype(np.float32) / 255.0 - 0.5) / 0.5).permute(2, 0, 1).unsqueeze(0)

    reference = OpenVLAAdapter(stand_in, tokenizer, NORM_STATS["libero_spatial"]["action"], image_processor=by_hand)
    frame = {"image": np.random.default_rng(1).integers(0, 256, size=(IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)}
    np.testing.assert_array_equal(remote.act(frame, INSTRUCTIONS[1]), reference.act(frame, INSTRUCTIONS[1]))
    assert not np.array_equal(
        remote.act(frame, INSTRUCTIONS[1]),
        OpenVLAAdapter(stand_in, tokenizer, NORM_STATS["bridge_orig"]["action"], image_processor=by_hand).act(
            frame, INSTRUCTIONS[1]
        ),
    )


def test_inspect_sanity_passes_with_the_flag(checkpoint, buildable, capsys) -> None:
    code = _exit_code(["inspect", "--sanity", str(checkpoint), "--trust-remote-code", "--unnorm-key", "libero_spatial"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert out.splitlines()[-1] == "all checks that apply passed"
    assert all(f"ok       {name}" in out for name in ("image", "instruction", "cache", "hooks", "value_vectors"))


def test_an_unknown_unnorm_key_and_a_missing_auto_map_are_one_line_errors(checkpoint, tmp_path, capsys) -> None:
    assert _exit_code(["inspect", str(checkpoint), "--trust-remote-code", "--unnorm-key", "nope"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "'nope'" in err and "['bridge_orig', 'libero_spatial']" in err
    bare = tmp_path / "no_auto_map"
    shutil.copytree(checkpoint, bare)
    config = json.loads((bare / "config.json").read_text())
    _write_json(bare / "config.json", {k: v for k, v in config.items() if k != "auto_map"})
    with pytest.raises(ModelError, match=r"config.json: key 'auto_map' is None; expected an object"):
        load_adapter(bare, trust_remote_code=True)


def test_without_a_key_the_structure_loads_and_acting_names_the_keys(checkpoint, buildable) -> None:
    adapter = load_adapter(checkpoint, trust_remote_code=True)
    assert adapter.n_layers == 2 and adapter.norm_stats is None
    with pytest.raises(ModelError, match=r"norm_stats has keys \['bridge_orig', 'libero_spatial'\].*--unnorm-key"):
        adapter.act(adapter.blank_observation(0), INSTRUCTIONS[0])


def test_the_sae_commands_that_load_a_policy_take_the_flag_too(checkpoint, buildable, remote) -> None:
    """`sae eval` / `sweep` / `browse --model` load the policy for action fidelity or steering: they pass
    --trust-remote-code down to the loader (refused without it, built with it)."""
    from types import SimpleNamespace

    from sae.metrics import fidelity_adapter

    sae = SimpleNamespace(d_in=remote.d_model, path=None)  # only the width is read before the model loads
    with pytest.raises(ModelError, match="--trust-remote-code"):
        fidelity_adapter(sae, checkpoint)
    assert type(fidelity_adapter(sae, checkpoint, trust_remote_code=True)).__name__ == "OpenVLAAdapter"
    import typer

    from steering.cli import app

    sae_commands = typer.main.get_command(app).commands["sae"].commands
    for command in ("eval", "sweep", "browse"):
        assert "--trust-remote-code" in [opt for p in sae_commands[command].params for opt in p.opts], command
