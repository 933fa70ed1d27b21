"""Fixtures for the steering tests: the interp tests' small models (tests/interp/conftest.py) and
the dataset tests' episode builder (tests/test_datasets.py), both loaded by path."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import pytest

TESTS = Path(__file__).resolve().parents[1]


def _load(name: str, path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_models = _load("_interp_test_models", TESTS / "interp" / "conftest.py")
_datasets = _load("_dataset_test_helpers", TESTS / "test_datasets.py")

# re-exported fixtures (pytest collects fixtures from a conftest's namespace)
concept_tokenizer = _models.concept_tokenizer
llama_adapter = _models.llama_adapter
openvla_adapter = _models.openvla_adapter
no_hooks_left = _models.no_hooks_left


@pytest.fixture(scope="session")
def demo_file(tmp_path_factory) -> Path:
    """Two short LIBERO-format demos (16x16 frames, random robot states)."""
    path = tmp_path_factory.mktemp("demos") / "demos.hdf5"
    return _datasets.write(path, [_datasets.make_episode(4, 0), _datasets.make_episode(3, 1)])


@pytest.fixture(scope="session")
def llama_dir(tmp_path_factory, concept_tokenizer) -> Path:
    """A saved tiny Llama with the concept tokenizer: what `vla-steer MODEL` commands load."""
    path = tmp_path_factory.mktemp("model") / "tiny-llama"
    _models.build_family("llama").save_pretrained(path)
    concept_tokenizer.save_pretrained(path)
    return path
