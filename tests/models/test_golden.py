"""Golden outputs: saved directories carry inputs and the ids produced at save time; loading
recomputes them and names the first sample that differs (interp.models.golden)."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file, save_file

from interp import hf_compat
from interp.models import checkpoint_path
from interp.models.golden import GOLDEN_FILE, GOLDEN_TENSORS
from interp.models.model_dirs import verify_model_dir, write_model_dir_golden
from interp.models.tiny_vla import TinyVLA, load_base_lm, save_base_lm
from steering.cli import main
from vla_steer.errors import ModelError

from .test_tiny_vla import _full_recompute_decode


@pytest.fixture(scope="module")
def saved(tmp_path_factory, small_vla):
    return small_vla.save_pretrained(tmp_path_factory.mktemp("golden") / "vla")


@pytest.fixture(scope="module")
def saved_lm(tmp_path_factory, small_vla, tokenizer):
    return save_base_lm(small_vla.language_model, tokenizer, tmp_path_factory.mktemp("golden") / "lm")


@pytest.fixture
def copy_of(tmp_path):
    def copy(directory):
        return shutil.copytree(directory, tmp_path / directory.name)

    return copy


def test_golden_files_hold_the_ids_the_model_gives_its_stored_observations(saved, small_vla):
    record = json.loads((saved / GOLDEN_FILE).read_text())
    observations = load_file(str(saved / GOLDEN_TENSORS))  # read back with safetensors' numpy API
    assert (saved / GOLDEN_TENSORS).stat().st_size < 64_000
    images = observations["agentview_image"]
    assert images.dtype == np.uint8 and images.shape[1:] == (32, 32, 3)
    assert record["written_with"]["transformers"] == hf_compat.transformers_version()
    assert len(record["samples"]) == 6 and all(s["margin"] > 0 for s in record["samples"])
    for sample in record["samples"]:
        obs = {key: value[sample["observation"]] for key, value in observations.items()}
        assert sample["action_ids"] == _full_recompute_decode(small_vla, obs, sample["instruction"])


def test_saving_keeps_the_training_mode_and_the_weights(tmp_path, small_vla):
    before = {k: v.clone() for k, v in small_vla.state_dict().items()}
    small_vla.train()
    try:
        small_vla.save_pretrained(tmp_path / "m")
        assert small_vla.training
    finally:
        small_vla.eval()
    assert all(torch.equal(before[k], v) for k, v in small_vla.state_dict().items())


def test_load_fires_when_the_cache_argument_is_dropped(saved, cache_dropped):
    first = json.loads((saved / GOLDEN_FILE).read_text())["samples"][0]
    with pytest.raises(ModelError) as err:
        TinyVLA.from_pretrained(saved)
    message = str(err.value)
    assert f"{GOLDEN_FILE}: sample 0 (instruction {first['instruction']!r})" in message
    assert f"not the {first['action_ids']} stored" in message
    assert "call argument is being dropped" in message and "transformers" in message
    TinyVLA.from_pretrained(saved, verify=False)  # the check can be skipped knowingly


def test_saving_refuses_when_cached_decoding_disagrees_with_a_full_forward(
    tmp_path, small_vla, tokenizer, cache_dropped
):
    with pytest.raises(ModelError, match="refusing to write golden outputs"):
        small_vla.save_pretrained(tmp_path / "m")
    assert not (tmp_path / "m").exists()
    with pytest.raises(ModelError, match="refusing to write golden outputs"):
        save_base_lm(small_vla.language_model, tokenizer, tmp_path / "lm")


def _another_action_id(model, token_id: int) -> int:
    return token_id - 1 if token_id > model.bins.first_id else token_id + 1


def test_a_tampered_golden_file_names_the_sample_and_both_ids(saved, copy_of, small_vla):
    broken = copy_of(saved)
    record = json.loads((broken / GOLDEN_FILE).read_text())
    sample = record["samples"][2]
    got = sample["action_ids"]
    sample["action_ids"] = [_another_action_id(small_vla, got[0]), *got[1:]]
    (broken / GOLDEN_FILE).write_text(json.dumps(record))
    expected = re.escape(
        f"sample 2 (instruction {sample['instruction']!r}): KV-cached decoding gives action ids "
        f"{got}, not the {sample['action_ids']} stored at save time (1 of 6 samples differ"
    )
    with pytest.raises(ModelError, match=expected):
        TinyVLA.from_pretrained(broken)


def test_tampered_or_missing_observations_name_the_file(saved, copy_of):
    broken = copy_of(saved)
    tensors = load_file(str(broken / GOLDEN_TENSORS))
    tensors["agentview_image"] = 255 - tensors["agentview_image"]
    save_file(tensors, str(broken / GOLDEN_TENSORS))
    with pytest.raises(ModelError, match=rf"{GOLDEN_TENSORS} is not the file .*sha256"):
        TinyVLA.from_pretrained(broken)
    (broken / GOLDEN_TENSORS).unlink()
    with pytest.raises(ModelError, match=rf"{GOLDEN_TENSORS} is missing"):
        TinyVLA.from_pretrained(broken)


def test_a_directory_without_golden_outputs_says_how_to_get_them(saved, copy_of):
    broken = copy_of(saved)
    (broken / GOLDEN_FILE).unlink()
    with pytest.raises(ModelError, match=rf"{GOLDEN_FILE} is missing.*verify=False.*--write-golden"):
        TinyVLA.from_pretrained(broken)
    TinyVLA.from_pretrained(broken, verify=False)
    assert "wrote" in write_model_dir_golden(broken, observations="synthetic")
    TinyVLA.from_pretrained(broken)


def test_base_lm_golden_prompts_and_their_guard(saved_lm, copy_of, cache_dropped, monkeypatch):
    record = json.loads((saved_lm / GOLDEN_FILE).read_text())
    assert record["kind"] == "base_lm" and all(len(s["next_ids"]) == record["new_tokens"] for s in record["samples"])
    first = record["samples"][0]
    with pytest.raises(ModelError, match=re.escape(f"sample 0 (prompt {first['prompt']!r}): KV-cached greedy")):
        load_base_lm(saved_lm)
    monkeypatch.undo()  # the cache reaches the decoder again
    load_base_lm(saved_lm)
    broken = copy_of(saved_lm)
    first["next_ids"] = [(first["next_ids"][0] + 1) % 300, *first["next_ids"][1:]]
    (broken / GOLDEN_FILE).write_text(json.dumps(record))
    with pytest.raises(
        ModelError,
        match=re.escape(f"sample 0 (prompt {first['prompt']!r})")
        + ".*"
        + re.escape(f"not the {first['next_ids']} stored"),
    ):
        load_base_lm(broken)


@pytest.mark.parametrize("name", ["tiny-vla-default", "base-lm", "tiny-pi05-default", "tiny-pi05-default/base_lm"])
def test_shipped_checkpoints_reproduce_their_golden_outputs(name):
    assert verify_model_dir(checkpoint_path(name)).startswith(f"verified {checkpoint_path(name)}")


def test_cli_inspect_verify_prints_one_line_and_exits_2_on_a_mismatch(saved, copy_of, capsys, small_vla):
    def cli(*args):
        capsys.readouterr()
        try:
            main([str(a) for a in args])
            code = 0
        except SystemExit as done:
            code = int(done.code or 0)
        return (code, *capsys.readouterr())

    code, out, _ = cli("inspect", "--verify", saved)
    assert code == 0 and out.startswith(f"verified {saved}") and len(out.strip().splitlines()) == 1
    broken = copy_of(saved)
    record = json.loads((broken / GOLDEN_FILE).read_text())
    ids = record["samples"][0]["action_ids"]
    ids[0] = _another_action_id(small_vla, ids[0])
    (broken / GOLDEN_FILE).write_text(json.dumps(record))
    code, out, err = cli("inspect", "--verify", broken)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert err.startswith("error: ") and "sample 0" in err and "Traceback" not in err
