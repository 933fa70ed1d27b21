"""Steering spec files: the shipped presets belong to the shipped model, `evaluate --steer` applies
them in real episodes, experiment conditions read the same files, and errors name file and key."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from steering.directions import random_direction
from steering.experiment.conditions import norm_matched, point_direction
from steering.experiment.spec import SpecError
from steering.experiment.steer_specs import check_preset, choose_alpha
from steering.experiment.validation import load_steer_spec, parse_spec, read_spec_file
from steering.vectors import load_vectors

PRESETS = Path(__file__).resolve().parents[2] / "steering" / "presets" / "tiny-vla-default"
NAMES = ("faster", "slower", "higher")


def _cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "steering.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=600
    )


#: The shipped presets per model (tiny-pi05-default ships no `higher`: PROVENANCE.md says why).
SHIPPED = [(model, name) for model in ("tiny-vla-default", "tiny-pi05-default") for name in NAMES]
SHIPPED.remove(("tiny-pi05-default", "higher"))


@pytest.mark.parametrize("model, name", SHIPPED)
def test_each_preset_fits_the_model_it_names(model: str, name: str) -> None:
    folder = PRESETS.parent / model
    path = folder / f"{name}.yaml"
    assert check_preset(path) == []
    condition = load_steer_spec(path)
    assert condition["_steer_spec"]["model"] == model
    assert Path(condition["vectors"]).parent == folder  # its direction file ships beside it
    assert np.linalg.norm(load_vectors(condition["vectors"]).methods[condition.get("method", "residual")].direction) > 0


def test_a_preset_of_another_checkpoint_is_flagged(tmp_path: Path) -> None:
    raw = yaml.safe_load((PRESETS / "faster.yaml").read_text())
    shutil.copy(PRESETS / raw["vectors"], tmp_path / raw["vectors"])
    raw["weights_sha256"] = "0" * 64
    raw["layer"] = 7
    (tmp_path / "faster.yaml").write_text(yaml.safe_dump(raw))
    problems = " ".join(check_preset(tmp_path / "faster.yaml"))
    assert "records weights_sha256 " + "0" * 64 in problems
    assert "layer 7 outside the 4 layers" in problems


def _episode_actions(run: Path) -> np.ndarray:
    (record,) = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    assert record["error"] is None
    return np.array(record["actions"])


def test_evaluate_steer_changes_actions_in_a_real_episode(tmp_path: Path) -> None:
    common = [
        "evaluate",
        "--model",
        "tiny-vla-default",
        "--task",
        "stove_on",
        "--episodes",
        "1",
        "--seed",
        "3",
        "--max-steps",
        "6",
        "--quiet",
    ]
    plain = _cli(*common, "--out", str(tmp_path / "plain"))
    steered = _cli(*common, "--steer", str(PRESETS / "faster.yaml"), "--out", str(tmp_path / "faster"))
    assert plain.returncode == 0 and steered.returncode == 0, plain.stderr + steered.stderr
    a, b = _episode_actions(tmp_path / "plain"), _episode_actions(tmp_path / "faster")
    assert a.shape == b.shape == (6, 7)
    assert np.linalg.norm(b[:, :3], axis=1).mean() > np.linalg.norm(a[:, :3], axis=1).mean()
    config = json.loads((tmp_path / "faster" / "config.json").read_text())
    assert config["intervention"]["steer_spec"] == str((PRESETS / "faster.yaml").resolve())
    assert json.loads((tmp_path / "plain" / "config.json").read_text())["intervention"] is None
    # a resume with another (or no) intervention is refused: the run belongs to its spec
    again = _cli(*common, "--out", str(tmp_path / "faster"))
    assert again.returncode == 2 and "intervention" in again.stderr


def _bad_spec(tmp_path: Path, **changes) -> Path:
    raw = {**yaml.safe_load((PRESETS / "faster.yaml").read_text()), **changes}
    raw["vectors"] = str(PRESETS / raw["vectors"])
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({k: v for k, v in raw.items() if v is not None}))
    return path


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"alpha": "fast"}, "bad.yaml key 'alpha' is 'fast'; expected a finite number"),
        ({"positions": "elbow"}, "bad.yaml key 'positions' is 'elbow'; expected one of all, last"),
        ({"layer": 9}, "bad.yaml key 'layer' is 9; expected a block index 0..3"),
        ({"alpha": None}, "bad.yaml: missing key(s) 'alpha'"),
        ({"colour": "red"}, "bad.yaml: unknown key(s) 'colour' for type 'vector'"),
    ],
)
def test_a_bad_steering_spec_is_one_line_naming_file_and_key(tmp_path: Path, changes: dict, message: str) -> None:
    spec = _bad_spec(tmp_path, **changes)
    result = _cli(
        "evaluate",
        "--model",
        "tiny-vla-default",
        "--task",
        "stove_on",
        "--episodes",
        "1",
        "--max-steps",
        "2",
        "--steer",
        str(spec),
        "--out",
        str(tmp_path / "run"),
        "--quiet",
    )
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and message in result.stderr, result.stderr
    assert str(spec) in result.stderr
    assert not (tmp_path / "run").exists() or not (tmp_path / "run" / "episodes.jsonl").exists()


def _experiment(tmp_path: Path, conditions: list) -> Path:
    path = tmp_path / "spec.yaml"
    path.write_text(
        yaml.safe_dump({"model": "tiny-vla-default", "tasks": ["stove_on"], "episodes": 1, "conditions": conditions})
    )
    return path


def test_experiment_conditions_read_the_same_spec_and_match_a_random_control(tmp_path: Path) -> None:

    shutil.copytree(PRESETS, tmp_path / "presets")
    spec_path = _experiment(
        tmp_path,
        [
            {"name": "unsteered", "type": "unsteered"},
            {"name": "faster", "type": "spec", "file": "presets/faster.yaml", "alpha": [1.0, 2.0]},
            {"name": "random", "type": "random_vector", "matched_to": "faster", "seed": 4},
        ],
    )
    spec = parse_spec(read_spec_file(spec_path), spec_path)
    points = {p.id: p for p in spec.grid()}
    assert set(points) == {"unsteered", "faster@alpha=1.0", "faster@alpha=2.0", "random@alpha=1.0", "random@alpha=2.0"}
    preset = load_steer_spec(tmp_path / "presets" / "faster.yaml")
    faster, random = points["faster@alpha=2.0"], points["random@alpha=2.0"]
    for key in ("layer", "positions", "phase", "method"):
        assert faster.param(key) == random.param(key) == preset[key]
    assert faster.param("vectors") == random.param("vectors") == str((tmp_path / "presets" / preset["vectors"]))
    assert faster.type == "vector" and random.type == "random_vector"


def test_an_other_concept_control_acts_at_the_site_and_norm_of_its_target(tmp_path: Path) -> None:

    shutil.copytree(PRESETS, tmp_path / "presets")
    spec_path = _experiment(
        tmp_path,
        [
            {"name": "unsteered", "type": "unsteered"},
            {"name": "faster", "type": "spec", "file": "presets/faster.yaml"},
            {
                "name": "height_there",
                "type": "other_vector",
                "vectors": "presets/higher.safetensors",
                "matched_to": "faster",
            },
        ],
    )
    spec = parse_spec(read_spec_file(spec_path), spec_path)
    points = {p.condition: p for p in spec.grid()}
    faster, other = points["faster"], points["height_there"]
    assert other.type == "other_vector" and other.param("norm_of") == faster.param("vectors")
    for key in ("alpha", "layer", "positions", "phase"):
        assert other.param(key) == faster.param(key)
    layer, direction = norm_matched(other, point_direction(other, spec.resolve)[1], spec.resolve)
    target = load_vectors(tmp_path / "presets" / "faster.safetensors").methods["residual"].direction
    higher = load_vectors(tmp_path / "presets" / "higher.safetensors")
    assert layer == faster.param("layer")  # the target's site (its layer and positions), not the file's own
    assert other.param("positions") == faster.param("positions") != higher.metadata["positions"]
    assert np.isclose(np.linalg.norm(direction), np.linalg.norm(target))
    cosine = direction @ higher.methods["residual"].direction
    assert np.isclose(cosine, np.linalg.norm(direction) * np.linalg.norm(higher.methods["residual"].direction))


def test_an_other_concept_control_needs_its_target_or_a_norm(tmp_path: Path) -> None:

    shutil.copytree(PRESETS, tmp_path / "presets")
    lone = {"name": "o", "type": "other_vector", "vectors": "presets/higher.safetensors", "alpha": 1.0}
    spec_path = _experiment(tmp_path, [lone])
    with pytest.raises(SpecError, match="missing key\\(s\\) 'norm_of'"):
        parse_spec(read_spec_file(spec_path), spec_path)
    spec_path = _experiment(
        tmp_path, [{"name": "f", "type": "spec", "file": "presets/faster.yaml"}, {**lone, "matched_to": "f"}]
    )
    with pytest.raises(SpecError, match="takes .* from 'f'; remove 'alpha'"):
        parse_spec(read_spec_file(spec_path), spec_path)


def test_random_direction_has_the_norm_and_not_the_direction() -> None:
    like = np.arange(1.0, 129.0)
    a, b = random_direction(like, 0), random_direction(like, 1)
    assert np.isclose(np.linalg.norm(a), np.linalg.norm(like)) and np.isclose(np.linalg.norm(b), np.linalg.norm(like))
    assert abs(a @ like) / np.linalg.norm(like) ** 2 < 0.35 and not np.allclose(a, b)
    np.testing.assert_array_equal(a, random_direction(like, 0))


def test_a_bad_spec_file_in_an_experiment_names_the_experiment_the_condition_and_the_key(tmp_path: Path) -> None:
    bad = _bad_spec(tmp_path, phase=3)
    spec_path = _experiment(tmp_path, [{"name": "f", "type": "spec", "file": bad.name}])

    with pytest.raises(SpecError) as err:
        parse_spec(read_spec_file(spec_path), spec_path)
    assert str(err.value) == (
        f"{spec_path}: conditions[0] ('f') key 'file': {bad} key 'phase' is 3; expected 'every_step' or 'prefill'"
    )


def test_choose_alpha_takes_the_goal_reaching_alpha_that_keeps_most_success(tmp_path: Path) -> None:
    def point(alpha, disp, success):
        return {"params": {"alpha": alpha}, "displacement_per_step": disp, "success_rate": success, "episodes": 8}

    conditions = {
        "unsteered": {"params": {}, "displacement_per_step": 0.010, "success_rate": 1.0, "episodes": 8},
        "f@alpha=2.0": point(2.0, 0.012, 1.0),
        "f@alpha=4.0": point(4.0, 0.0145, 0.875),
        "f@alpha=6.0": point(6.0, 0.016, 0.9),
        "f@alpha=8.0": point(8.0, 0.020, 0.5),
        "f@alpha=7.0": point(7.0, 0.017, 0.875),
    }
    (tmp_path / "summary.json").write_text(json.dumps({"conditions": conditions}))
    assert choose_alpha(tmp_path, "f", "displacement_per_step", 0.4)["alpha"] == 6.0  # 0.9 beats 0.875
    assert choose_alpha(tmp_path, "f", "displacement_per_step", 0.4, min_success=0.95)["alpha"] == 2.0
    closest = choose_alpha(tmp_path, "f", "displacement_per_step", 0.8)
    assert closest["alpha"] == 7.0 and "no alpha reached the goal" in closest["reason"]
    assert choose_alpha(tmp_path, "f", "displacement_per_step", -0.3)["alpha"] == 2.0  # none lowers it: closest


EXPERIMENTS = sorted(p for p in PRESETS.parent.glob("*/*.yaml") if "conditions" in yaml.safe_load(p.read_text()))


@pytest.mark.parametrize("path", EXPERIMENTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_the_shipped_tuning_and_held_out_specs_parse_and_name_files_that_ship(path: Path) -> None:

    spec = parse_spec(read_spec_file(path), path)
    assert spec.model == path.parent.name
    named = {p.param(k) for p in spec.grid() for k in ("vectors", "norm_of") if p.param(k)}
    assert named and all(Path(spec.resolve(f)).is_file() for f in named), named


#: The experiment specs shipped beside the presets (their tuning, held-out and frontier runs).
EXPERIMENT_SPECS = sorted(
    path for path in PRESETS.parent.glob("*/*.yaml") if "conditions" in (yaml.safe_load(path.read_text()) or {})
)


@pytest.mark.parametrize("path", EXPERIMENT_SPECS, ids=lambda path: f"{path.parent.name}/{path.name}")
def test_each_shipped_experiment_spec_validates(path: Path) -> None:
    spec = parse_spec(read_spec_file(path), path)
    assert spec.model == path.parent.name and spec.grid()
