"""Loading adapters from local directories, `inspect_model`, and `vla-steer inspect`."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from interp.adapters import HFCausalLMAdapter, OpenVLAAdapter
from interp.adapters.inspect import (
    ADAPTER_LOADERS,
    AdapterLoader,
    inspect_model,
    load_adapter,
    register_loader,
)
from vla_steer.errors import ModelError

VLA_STEER = Path(__file__).resolve().parents[2] / ".venv" / "bin" / "vla-steer"


@pytest.fixture(scope="module")
def llama_dir(tmp_path_factory, make_llama, make_tokenizer) -> Path:
    path = tmp_path_factory.mktemp("tiny-llama")
    make_llama(128).save_pretrained(path)
    make_tokenizer(128).save_pretrained(path)
    return path


def test_load_adapter_reads_the_saved_weights(llama_dir) -> None:
    adapter = load_adapter(llama_dir)
    assert isinstance(adapter, HFCausalLMAdapter) and adapter.tokenizer is not None
    weights = load_file(llama_dir / "model.safetensors")  # read back with another library
    torch.testing.assert_close(adapter.value_vector_matrix(1), weights["model.layers.1.mlp.down_proj.weight"].T)
    assert adapter.describe_token(adapter.tokenizer.convert_tokens_to_ids("drawer")) == "drawer"


def test_inspect_model_text(llama_dir) -> None:
    text = inspect_model(llama_dir)
    assert f"source          {llama_dir}" in text
    assert "LlamaForCausalLM (adapter hf_causal_lm)" in text
    assert "vocabulary      128 ids (unembedding 128 x 32; tokenizer 128 tokens)" in text
    assert "action tokens   none" in text
    assert "layer group     language (default): 2 layers, d_model 32, d_ffn 64" in text
    assert "  down_proj     model.layers.{i}.mlp.down_proj" in text
    assert "  final_norm    model.norm" in text
    assert "unembedding     lm_head.weight" in text


def test_inspect_an_adapter_shows_action_tokens(make_llama, make_tokenizer) -> None:
    root = torch.nn.Module()
    root.language_model = make_llama(32064)
    text = inspect_model(OpenVLAAdapter(root, make_tokenizer(32000)))
    assert (
        "action tokens   256, ids 31744..31999 (<act bin 255 = +0.996> .. <act bin 0 = -0.996>; "
        "OpenVLA's order: the last id is bin 0)" in text
    )
    assert "  block         language_model.model.layers.{i}" in text


def test_bad_directories_name_the_missing_file(tmp_path, llama_dir) -> None:
    with pytest.raises(ModelError, match="model directory not found: .*nowhere"):
        load_adapter(tmp_path / "nowhere")
    with pytest.raises(ModelError, match=r"config\.json is missing"):
        load_adapter(tmp_path)
    (tmp_path / "config.json").write_text((llama_dir / "config.json").read_text())
    with pytest.raises(ModelError, match=r"model\.safetensors is missing"):
        load_adapter(tmp_path)
    (tmp_path / "pytorch_model.bin").write_bytes(b"")
    with pytest.raises(ModelError, match="pickle"):
        load_adapter(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "no_such_model"}))
    with pytest.raises(ModelError, match=r"config\.json: model_type 'no_such_model'"):
        load_adapter(tmp_path)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(ModelError, match="not valid JSON"):
        load_adapter(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "openvla"}))
    with pytest.raises(ModelError, match="transformers 4.40"):
        load_adapter(tmp_path)


def test_registered_loaders_take_precedence(tmp_path, llama_dir) -> None:
    (tmp_path / "custom.marker").write_text("")
    seen = []

    def load(path: Path) -> HFCausalLMAdapter:
        seen.append(path)
        return load_adapter(llama_dir)

    register_loader("custom", AdapterLoader(lambda p: (p / "custom.marker").is_file(), load, "test loader"))
    try:
        assert isinstance(load_adapter(tmp_path), HFCausalLMAdapter) and seen == [tmp_path]
    finally:
        del ADAPTER_LOADERS["custom"]


def test_tiny_vla_marker_with_no_kind_names_the_file(tmp_path) -> None:
    (tmp_path / "vla_steer_tiny_vla.json").write_text("{}")
    with pytest.raises(ModelError, match="vla_steer_tiny_vla.json.*kind"):
        load_adapter(tmp_path)


def test_cli_inspect(llama_dir, tmp_path) -> None:
    done = subprocess.run(
        [str(VLA_STEER), "inspect", "--model", str(llama_dir)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert "layer group     language (default): 2 layers, d_model 32, d_ffn 64" in done.stdout
    assert "model.layers.{i}.mlp.down_proj" in done.stdout
    missing = tmp_path / "missing"
    done = subprocess.run([str(VLA_STEER), "inspect", str(missing)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    deprecation, error = done.stderr.strip().splitlines()  # the old positional spelling still works
    assert deprecation.startswith("warning: `vla-steer inspect MODEL` is deprecated")
    assert error.startswith(f"error: model directory not found: {missing} (shipped checkpoints")
    assert "Traceback" not in done.stderr and done.stdout == ""
