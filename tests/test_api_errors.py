"""The Python API, where no CLI check stands in front of it: every loader refuses a broken file with
the toolkit's error (a :class:`vla_steer.errors.VlaSteerError` subclass naming the path), never a
raw KeyError, AttributeError, JSONDecodeError, OSError or a library's own exception.

Each loader first loads a valid artifact (built by the library's own writer, or for the text
formats written as that writer does), so a refusal below is of the damage, not of the artifact;
then each broken copy: missing, a directory where a file goes (a file where a directory goes),
empty, truncated and random bytes, and for an artifact that is a directory each of its files made
empty, truncated and random bytes.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from vla_steer.errors import VlaSteerError

TESTS = Path(__file__).resolve().parent
CHECKPOINTS = TESTS.parent / "interp" / "models" / "checkpoints"
DAMAGE = ("empty", "truncated", "random bytes")


def _load(name: str, path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_sae = _load("_api_errors_sae_conftest", TESTS / "sae" / "conftest.py")


def damage(file: Path, how: str) -> None:
    """``file`` made empty, cut to half its length, or replaced by as many random bytes (64 at least)."""
    data = file.read_bytes()
    kept = {"empty": b"", "truncated": data[: len(data) // 2], "random bytes": os.urandom(max(len(data), 64))}
    file.write_bytes(kept[how])


def broken_copies(valid: Path, work: Path, unread: tuple[str, ...] = ()) -> Iterator[tuple[str, Path]]:
    """(what is wrong, a copy of ``valid`` so broken), one at a time (each in a folder of its own);
    ``unread``: files of a directory that the loader does not read (left whole)."""
    yield "missing", work / "nowhere" / valid.name
    swapped = work / "swapped" / valid.name
    if valid.is_dir():
        swapped.parent.mkdir()
        swapped.write_text("a file where a directory goes\n")
        yield "a file, not a directory", swapped
        (work / "empty_dir" / valid.name).mkdir(parents=True)
        yield "an empty directory", work / "empty_dir" / valid.name
        files = sorted(p.relative_to(valid) for p in valid.rglob("*") if p.is_file() and p.name not in unread)
    else:
        swapped.mkdir(parents=True)
        yield "a directory, not a file", swapped
        files = [Path()]
    for i, name in enumerate(files):
        for how in DAMAGE:
            copy = work / f"{i}_{how.replace(' ', '_')}" / valid.name
            copy.parent.mkdir()
            (shutil.copytree if valid.is_dir() else shutil.copy)(valid, copy)
            damage(copy / name if valid.is_dir() else copy, how)
            yield f"{name or valid.name} {how}", copy


def assert_refused_as_toolkit_errors(
    load: Callable[[Path], object], valid: Path, work: Path, unread: tuple[str, ...] = ()
) -> None:
    """``load(valid)`` works; ``load`` of each broken copy raises a VlaSteerError naming the path given
    (or a file under it). Every case is tried; the failure lists each one that leaked something else."""
    load(valid)
    leaks, unnamed, accepted = [], [], []
    for what, path in broken_copies(valid, work, unread):
        try:
            load(path)
            accepted.append(what)
        except VlaSteerError as err:
            if str(path) not in str(err) and str(path.resolve()) not in str(err):
                unnamed.append(f"{what}: {err}")
        except Exception as err:  # the thing under test: anything else is a leak
            leaks.append(f"{what}: {type(err).__module__}.{type(err).__name__}: {str(err)[:120]}")
    assert not leaks, "raw exceptions leaked:\n" + "\n".join(leaks)
    assert not unnamed, "errors that do not name the path:\n" + "\n".join(unnamed)
    assert not accepted, f"broken copies loaded without an error: {accepted}"


# ----- valid artifacts, from the library's writers --------------------------------------------------------
@pytest.fixture(scope="module")
def artifacts(tmp_path_factory) -> dict[str, Path]:
    from rollouts.convert import convert
    from rollouts.runner import episode_log
    from steering.vectors import ConceptVectors, MethodVectors, save_vectors

    root = tmp_path_factory.mktemp("api_valid")
    shutil.copytree(CHECKPOINTS / "tiny-vla-default-saes" / "l2-instruction-topk32", root / "sae")
    _sae.write_store(root / "acts.h5", np.random.default_rng(0).normal(size=(32, 128)).astype(np.float32))
    direction = np.random.default_rng(1).normal(size=128).astype(np.float32)
    vectors = ConceptVectors("open", 2, {"residual": MethodVectors(direction, "residual")})
    save_vectors(vectors, root / "vec.safetensors")
    _sae.demo_file(root / "demos.hdf5", ["open the drawer", "close the drawer"], steps=3, size=16)
    convert(root / "demos.hdf5", root / "demos_v3")
    (root / "spec.yaml").write_text(
        "model: tiny-vla-default\ntasks: [stove_on]\nepisodes: 1\nmax_steps: 2\n"
        "conditions:\n  - {name: unsteered, type: unsteered}\n"
    )
    (root / "run").mkdir()
    (root / "run" / "config.json").write_text(json.dumps({"kind": "experiment"}))
    with episode_log(root / "run") as log:
        log.append({"condition": "unsteered", "task": "stove_on", "seed": 0, "success": True})
    unsteered = {"params": {}, "displacement_per_step": 0.01, "success_rate": 1.0, "episodes": 1}
    (root / "run" / "summary.json").write_text(json.dumps({"conditions": {"unsteered": unsteered}}))
    (root / "steer.yaml").write_text(f"type: vector\nvectors: {root / 'vec.safetensors'}\nlayer: 2\nalpha: 1.5\n")
    return {p.name: p for p in root.iterdir()}


# ----- the loaders ----------------------------------------------------------------------------------------
def test_an_sae_directory(artifacts, tmp_path):
    from sae.io import SPARSITY_FILE, load_sae

    # sparsity.safetensors is SAELens' layout for other tools: no loader here reads it
    assert_refused_as_toolkit_errors(load_sae, artifacts["sae"], tmp_path, unread=(SPARSITY_FILE,))


def test_an_activation_store(artifacts, tmp_path):
    from interp.activations import ActivationStore

    def read(path: Path) -> None:
        with ActivationStore(path) as store:
            store.read(0, store.n_rows)
            store.index("task")

    assert_refused_as_toolkit_errors(read, artifacts["acts.h5"], tmp_path)


def test_a_vectors_file(artifacts, tmp_path):
    from steering.vectors import load_vectors

    assert load_vectors(artifacts["vec.safetensors"]).methods["residual"].direction.shape == (128,)
    assert_refused_as_toolkit_errors(load_vectors, artifacts["vec.safetensors"], tmp_path)


def test_a_model_directory(tmp_path):
    from interp.adapters.inspect import load_adapter

    with _sae.one_thread():
        assert_refused_as_toolkit_errors(load_adapter, CHECKPOINTS / "tiny-vla-default", tmp_path)


def test_an_experiment_spec(artifacts, tmp_path):
    from steering.experiment.validation import load_spec

    assert load_spec(artifacts["spec.yaml"]).episodes == 1
    assert_refused_as_toolkit_errors(load_spec, artifacts["spec.yaml"], tmp_path)


def test_a_steering_spec(artifacts, tmp_path):
    from steering.experiment.validation import load_steer_spec

    assert load_steer_spec(artifacts["steer.yaml"])["alpha"] == 1.5
    assert_refused_as_toolkit_errors(load_steer_spec, artifacts["steer.yaml"], tmp_path)


def _read_every_demo(path: Path) -> None:
    """Open the demonstrations and read each one's arrays and both cameras' first frame (reads are lazy)."""
    from rollouts.datasets import open_demos

    with open_demos(path) as demos:
        for demo in demos:
            assert len(demo.actions) == len(demo.states)
            for camera in ("agentview_rgb", "eye_in_hand_rgb"):
                demo.images(camera, frames=slice(0, 1))


@pytest.mark.parametrize("name", ["demos.hdf5", "demos_v3"], ids=["LIBERO HDF5", "LeRobotDataset v3"])
def test_demonstrations(name, artifacts, tmp_path):
    # meta/stats.json: lerobot's normalisation statistics, for its training; the reader has no use for them
    assert_refused_as_toolkit_errors(_read_every_demo, artifacts[name], tmp_path, unread=("stats.json",))


def test_an_experiment_run_folder(artifacts, tmp_path):
    """What `report`, `frontier` and `steer-spec --tuning` read of a run: its episodes and its summary."""
    from steering.experiment.report import check_run_dir
    from steering.experiment.steer_specs import sweep_conditions

    def read(path: Path) -> None:
        check_run_dir(path)
        sweep_conditions(path)

    assert_refused_as_toolkit_errors(read, artifacts["run"], tmp_path)
