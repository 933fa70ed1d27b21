"""Fixtures for the steering tests: the interp tests' small models (tests/interp/conftest.py) and
the dataset tests' episode builder (tests/test_datasets.py), both loaded by path."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import numpy as np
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


# ----- a functional-entanglement run with known effects (test_functional, test_findings) -----------
FUNCTIONAL_PRESETS = TESTS.parent / "steering" / "presets" / "tiny-vla-default"
FUNCTIONAL_FILES = {  # any three directions of the model: only their |cos| is read
    "faster": "faster.safetensors",
    "higher": "higher_L1_instruction.safetensors",
    "open": "slower.safetensors",
}
FUNCTIONAL_TASKS = ("close_drawer", "bowl_behind_plate")
FUNCTIONAL_EPISODES = 12


def _unsteered(task: str, episode: int, rng: np.random.Generator) -> dict:
    bowl = task.startswith("bowl")
    return {
        "displacement_per_step": 0.01 + 0.001 * rng.standard_normal(),
        "peak_carry_height": 0.25 + 0.01 * rng.standard_normal() if bowl else None,
        "drawer_opened": 0.0 if bowl else -0.13 + 0.005 * rng.standard_normal(),
        "knob_turned": 0.0,
        "bowl_front_of_plate": -0.1 + 0.01 * rng.standard_normal() if bowl else 0.0,
    }


def _steered(name: str, task: str, base: dict, rng: np.random.Generator) -> dict:
    """faster: +30 % speed; higher: +4 cm carry, half faster's speed-up, and a drawer change on the
    bowl tasks, where the drawer is not read; open: +5 cm drawer opening on the drawer task."""
    out = dict(base)
    noise = 1 + 0.02 * rng.standard_normal()
    if name == "faster":
        out["displacement_per_step"] = base["displacement_per_step"] * 1.3 * noise
    elif name == "higher":
        out["displacement_per_step"] = base["displacement_per_step"] * 1.15 * noise
        if task.startswith("bowl"):
            out["peak_carry_height"] = base["peak_carry_height"] + 0.04 * noise
            out["drawer_opened"] = 0.5
    elif name == "open" and task == "close_drawer":
        out["drawer_opened"] = base["drawer_opened"] + 0.05 * noise
    return out


def _episode(condition: str, name: str, task: str, episode: int, metrics: dict) -> dict:
    return {
        "condition": condition,
        "condition_name": name,
        "condition_type": "unsteered" if name == "unsteered" else "vector",
        "params": {} if name == "unsteered" else {"alpha": 2, "vectors": FUNCTIONAL_FILES[name]},
        "task": task,
        "style": "",
        "episode": episode,
        "seed": 1000 + episode,
        "success": True,
        "error": None,
        "metrics": metrics,
    }


@pytest.fixture
def functional_run(tmp_path: Path) -> Path:
    """A run of three concepts steered at alpha 2 on two tasks, with effects built in (_steered)."""
    rng = np.random.default_rng(0)
    lines = []
    for task in FUNCTIONAL_TASKS:
        for episode in range(FUNCTIONAL_EPISODES):
            base = _unsteered(task, episode, rng)
            lines.append(_episode("unsteered", "unsteered", task, episode, base))
            for name in FUNCTIONAL_FILES:
                lines.append(_episode(f"{name}@alpha=2", name, task, episode, _steered(name, task, base, rng)))
    (tmp_path / "episodes.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    conditions = [{"name": n, "type": "vector", "vectors": f, "alpha": [2]} for n, f in FUNCTIONAL_FILES.items()]
    (tmp_path / "spec.json").write_text(json.dumps({"base_dir": str(FUNCTIONAL_PRESETS), "conditions": conditions}))
    return tmp_path


#: A second method in the same run: (the concept it steers, the file whose direction it takes).
FUNCTIONAL_ALT = {"alt:faster": ("faster", "slower.safetensors"), "alt:higher": ("higher", "faster.safetensors")}


@pytest.fixture
def functional_methods_run(functional_run: Path) -> Path:
    """functional_run with a second method, ``alt``, steering faster and higher along other files'
    directions (other_vector conditions): its faster speeds the robot up as the residual's does, its
    higher lowers the carry by 4 cm on the bowl task (the wrong way)."""
    rng = np.random.default_rng(1)
    rows = [json.loads(line) for line in (functional_run / "episodes.jsonl").read_text().splitlines()]
    added = []
    for row in (r for r in rows if r["condition"] == "unsteered"):
        for name, (concept, file) in FUNCTIONAL_ALT.items():
            base = row["metrics"]
            metrics = _steered("faster", row["task"], base, rng) if concept == "faster" else dict(base)
            if concept == "higher":
                metrics["displacement_per_step"] = base["displacement_per_step"] * (1 + 0.02 * rng.standard_normal())
                if base["peak_carry_height"] is not None:
                    metrics["peak_carry_height"] = base["peak_carry_height"] - 0.04 * (1 + 0.02 * rng.standard_normal())
            episode = _episode(f"{name}@alpha=2", "unsteered", row["task"], row["episode"], metrics)
            params = {"alpha": 2, "vectors": file, "norm_of": FUNCTIONAL_FILES[concept], "norm_method": "residual"}
            added.append({**episode, "condition_name": name, "condition_type": "other_vector", "params": params})
    with (functional_run / "episodes.jsonl").open("a") as log:
        log.write("".join(json.dumps(row) + "\n" for row in added))
    spec = json.loads((functional_run / "spec.json").read_text())
    spec["conditions"] += [
        {"name": name, "type": "other_vector", "vectors": file, "norm_of": FUNCTIONAL_FILES[concept], "alpha": [2]}
        for name, (concept, file) in FUNCTIONAL_ALT.items()
    ]
    (functional_run / "spec.json").write_text(json.dumps(spec))
    return functional_run
