"""Resume and provenance: a run directory resumes only what it holds.

evaluate / experiment run record the model's identity in config.json and refuse a resume with
another; episodes.jsonl is appended through one path that first repairs a torn last line;
collect --suite keeps only files made with the same settings; sae sweep checks its inputs;
`report --markdown` regenerates the headline table from summary.json.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from interp.models import checkpoint_path
from rollouts.episode import RandomPolicy
from rollouts.runner import EvalConfig, evaluate, read_episodes
from steering.cli import main
from steering.experiment.run import run_experiment
from steering.experiment.validation import load_spec
from vla_steer.files import JsonlLog, RunMismatchError


def copy_model(dest: Path) -> Path:
    shutil.copytree(checkpoint_path(), dest)
    return dest


def nudge_weights(model_dir: Path) -> None:
    """The same directory, other weights (as after retraining into it): one element moves by 1e-5,
    too little to change an action id, so the model still passes its golden check on load."""
    from safetensors.numpy import load_file, save_file

    path = model_dir / "model.safetensors"
    tensors = load_file(path)
    name = next(k for k in sorted(tensors) if tensors[k].dtype.kind == "f")
    flat = tensors[name].reshape(-1).copy()
    flat[0] += 1e-5
    tensors[name] = flat.reshape(tensors[name].shape)
    save_file(tensors, path)


EVAL = ("evaluate", "--task", "stove_on", "--episodes", "1", "--max-steps", "2", "--quiet")


def test_evaluate_refuses_a_resume_with_another_model_and_overwrite_starts_over(tmp_path, cli):
    a, b, run = copy_model(tmp_path / "a"), copy_model(tmp_path / "b"), tmp_path / "run"
    nudge_weights(b)
    assert cli(*EVAL, "--model", a, "--out", run)[0] == 0
    code, _, err = cli(*EVAL, "--model", b, "--out", run)  # another model into the same --out
    assert code == 2 and len(err.strip().splitlines()) == 1 and err.startswith("error: ")
    assert f'model.path was "{a.resolve()}", now "{b.resolve()}"' in err
    assert "model.weights_sha256 was" in err and "--overwrite" in err
    config = json.loads((run / "config.json").read_text())
    assert config["model"]["path"] == str(a.resolve()) and len(config["model"]["weights_sha256"]) == 64
    assert {"env", "task", "style", "image_size", "max_steps", "seed", "intervention"} <= set(config)
    assert config["image_size"] == 64  # the policy's own size, the one rendered

    nudge_weights(a)  # same path, retrained weights
    code, _, err = cli(*EVAL, "--model", a, "--out", run)
    assert code == 2 and "model.weights_sha256 was" in err and "model.path" not in err
    assert [e["episode"] for e in read_episodes(run)] == [0]  # nothing was appended

    assert cli(*EVAL, "--model", b, "--out", run, "--overwrite")[0] == 0
    assert json.loads((run / "config.json").read_text())["model"]["path"] == str(b.resolve())
    assert len(list(read_episodes(run))) == 1


def test_evaluate_random_then_a_model_is_refused(tmp_path, cli):
    run = tmp_path / "run"
    assert cli(*EVAL, "--model", "random", "--out", run)[0] == 0
    code, _, err = cli(*EVAL, "--model", checkpoint_path(), "--out", run)
    assert code == 2 and 'model.name was "random"' in err and "policy was" in err


def test_evaluate_resume_with_more_episodes_is_still_allowed(tmp_path):
    evaluate(RandomPolicy(0), EvalConfig("stove_on", episodes=1, max_steps=3), tmp_path, quiet=True, model="random")
    evaluate(RandomPolicy(0), EvalConfig("stove_on", episodes=2, max_steps=3), tmp_path, quiet=True, model="random")
    assert sorted(e["episode"] for e in read_episodes(tmp_path)) == [0, 1]
    with pytest.raises(RunMismatchError, match="max_steps was 3, now 4"):
        evaluate(RandomPolicy(0), EvalConfig("stove_on", episodes=2, max_steps=4), tmp_path, quiet=True, model="random")


# ---- experiment run ---------------------------------------------------------------------------
def _vectors(path: Path, seed: int) -> Path:
    from interp.adapters.inspect import load_adapter
    from steering.vectors import ConceptVectors, MethodVectors, save_vectors

    d = load_adapter(checkpoint_path()).d_model
    direction = np.random.default_rng(seed).normal(size=d).astype(np.float32)
    save_vectors(ConceptVectors("open", 2, {"residual": MethodVectors(direction, "residual")}), path)
    return path


def test_experiment_run_records_the_model_and_direction_files_and_refuses_another(tmp_path, cli):
    model = copy_model(tmp_path / "model")
    vectors = _vectors(tmp_path / "open.safetensors", 0)
    shutil.copy(vectors, tmp_path / "orig")
    spec = {
        "name": "ident",
        "model": "model",
        "tasks": ["stove_on"],
        "episodes": 1,
        "max_steps": 2,
        "gifs": 0,
        "image_size": 32,
        "conditions": [
            {"name": "unsteered", "type": "unsteered"},
            {"name": "v", "type": "vector", "vectors": "open.safetensors", "alpha": 1.0, "layer": 2},
        ],
    }
    (tmp_path / "spec.yaml").write_text(yaml.safe_dump(spec))
    run = tmp_path / "run"
    assert cli("experiment", "run", tmp_path / "spec.yaml", "--out", run, "--quiet")[0] == 0
    _vectors(vectors, 1)  # the direction file changed under the run
    code, _, err = cli("experiment", "run", tmp_path / "spec.yaml", "--out", run, "--quiet")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert f"intervention.files.{vectors.resolve()} was" in err
    config = json.loads((run / "config.json").read_text())
    assert config["model"]["path"] == str(model.resolve()) and len(config["model"]["weights_sha256"]) == 64
    assert config["intervention"]["files"] == {str(vectors.resolve()): _sha(vectors.with_name("orig"))}
    assert config["intervention"]["conditions"] == spec["conditions"]
    assert (config["env"], config["tasks"], config["styles"], config["image_size"], config["max_steps"]) == (
        "tabletop",
        ["stove_on"],
        [""],
        32,
        2,
    )

    shutil.copy(tmp_path / "orig", vectors)
    nudge_weights(model)
    code, _, err = cli("experiment", "run", tmp_path / "spec.yaml", "--out", run, "--quiet")
    assert code == 2 and "model.weights_sha256 was" in err and "intervention" not in err

    code, out, _ = cli("experiment", "run", tmp_path / "spec.yaml", "--out", run, "--quiet", "--overwrite")
    assert code == 0 and len(list(read_episodes(run))) == 2


def _sha(path: Path) -> str:
    from vla_steer.files import file_sha256

    return file_sha256(path)


# ---- one append-and-resume path for episodes.jsonl --------------------------------------------------
def _random_spec(tmp_path: Path, episodes: int) -> Path:
    spec = {
        "name": "torn",
        "model": "random",
        "tasks": ["stove_on"],
        "episodes": episodes,
        "max_steps": 3,
        "gifs": 0,
        "image_size": 32,
        "conditions": [{"name": "unsteered", "type": "unsteered"}],
    }
    path = tmp_path / f"spec{episodes}.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def test_run_experiment_cuts_a_torn_last_line_before_appending(tmp_path):
    run = tmp_path / "run"
    run_experiment(load_spec(_random_spec(tmp_path, 2)), run, quiet=True)
    lines = (run / "episodes.jsonl").read_text().splitlines()
    (run / "episodes.jsonl").write_text(lines[0] + "\n" + lines[1][: len(lines[1]) // 2])  # killed mid-write
    summary = run_experiment(load_spec(_random_spec(tmp_path, 3)), run, quiet=True)
    records = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]  # all valid
    assert sorted(r["episode"] for r in records) == [0, 1, 2]
    assert summary["conditions"]["unsteered"]["episodes"] == 3
    assert json.loads((run / "summary.json").read_text())["conditions"]["unsteered"]["episodes"] == 3


def test_evaluate_and_run_experiment_share_the_resume_path(tmp_path, monkeypatch):
    calls = []
    original = JsonlLog.resume

    def spy(self):
        calls.append(self.path.name)
        return original(self)

    monkeypatch.setattr(JsonlLog, "resume", spy)
    evaluate(RandomPolicy(0), EvalConfig("stove_on", episodes=1, max_steps=2), tmp_path / "e", quiet=True)
    run_experiment(load_spec(_random_spec(tmp_path, 1)), tmp_path / "x", quiet=True)
    assert calls == ["episodes.jsonl", "episodes.jsonl"]


def test_jsonl_log_keeps_a_complete_last_record_without_its_newline(tmp_path):
    path = tmp_path / "log.jsonl"
    path.write_text('{"a": 1}\n{"a": 2}')  # killed between the record and its newline
    log = JsonlLog(path)
    assert log.resume() == [{"a": 1}, {"a": 2}]
    with log:
        log.append({"a": 3})
    assert [json.loads(line) for line in path.read_text().splitlines()] == [{"a": 1}, {"a": 2}, {"a": 3}]
    path.write_text('{"a": 1}\n{"a": 2}\n{"a": 3, "b')
    assert log.resume() == [{"a": 1}, {"a": 2}] and path.read_text().endswith("}\n")


def test_a_run_another_process_is_writing_is_refused_before_anything_is_touched(tmp_path):
    """Two evaluates on one run directory would each redo the missing episodes and write them twice:
    while one process holds the run, a second one (a real CLI process, here with --overwrite) stops
    with a one-line error naming the directory, and every file of the run is as it was."""
    import subprocess
    import sys

    from vla_steer.files import run_lock

    run = tmp_path / "run"
    run.mkdir()
    (run / "episodes.jsonl").write_text('{"episode": 0}\n{"episode": 1, "tor')  # a torn tail, left alone
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    command = [
        sys.executable,
        "-m",
        "steering.cli",
        "evaluate",
        "--model",
        "random",
        "--task",
        "stove_on",
        "--episodes",
        "2",
        "--max-steps",
        "2",
        "--quiet",
        "--overwrite",
        "--out",
        str(run),
    ]
    with run_lock(run):
        second = subprocess.run(command, capture_output=True, text=True, timeout=300)
        assert second.returncode == 2, second.stderr
        assert f"{run}: another process is writing this run" in second.stderr
        assert {p.name: p.read_bytes() for p in run.iterdir() if p.name != ".vla-steer.lock"} == before
    third = subprocess.run(command, capture_output=True, text=True, timeout=300)  # released: it runs
    assert third.returncode == 0, third.stderr
    assert sorted(r["episode"] for r in read_episodes(run)) == [0, 1]


# ---- collect --suite ------------------------------------------------------------------------------
SUITE = ("collect", "--suite", "default", "--episodes", "1", "--image-size", "16", "--workers", "2", "--quiet")


def test_collect_suite_resume_checks_settings_not_just_counts(tmp_path, cli):
    out = tmp_path / "demos"
    code, first, _ = cli(*SUITE, "--out", out)
    assert code == 0 and "0 files already complete, wrote 27" in first
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("*.hdf5")}
    code, again, _ = cli(*SUITE, "--out", out)
    assert code == 0 and "27 files already complete, wrote 0" in again  # not "wrote 27 files"
    assert {p: p.stat().st_mtime_ns for p in out.glob("*.hdf5")} == stamps

    for args, key in (
        (("--image-size", "32"), "image_size"),
        (("--seed", "1"), "seed"),
        (("--perturb", "0.2"), "perturb_fraction"),
    ):
        code, _, err = cli(*SUITE, *args, "--out", out)  # the manifest disagrees
        assert code == 2 and "suite.json" in err and f"with {key} " in err and len(err.strip().splitlines()) == 1
    (out / "suite.json").unlink()  # an interrupted first run has none
    code, _, err = cli(*SUITE, "--image-size", "32", "--out", out)
    assert code == 2 and ".hdf5: collected with image_size 16, this run asks for 32" in err
    code, _, err = cli(*SUITE, "--perturb", "0.2", "--out", out)
    assert code == 2 and "collected with perturb_fraction 0.5, this run asks for 0.2" in err
    from rollouts import collect as C  # files of another scripted expert

    assert C.EXPERT_VERSION == 3  # the command line's default
    code, _, err = cli(*SUITE, "--expert-version", "4", "--out", out)
    assert code == 2 and "collected with expert_version 3, this run asks for 4" in err
    assert {p: p.stat().st_mtime_ns for p in out.glob("*.hdf5")} == stamps  # nothing was rewritten


@pytest.mark.parametrize("given, expected", [((), 30), (("--episodes", "50"), 50), (("--episodes", "7"), 7)])
def test_collect_suite_episodes_50_means_50(tmp_path, capsys, monkeypatch, given, expected):
    from rollouts import collect as C

    seen = {}

    class Seen(Exception):
        pass

    def fake_suite(out, episodes, *args, **kwargs):
        seen["episodes"] = episodes
        raise Seen

    monkeypatch.setattr(C, "collect_suite", fake_suite)
    with pytest.raises(Seen):
        main(["collect", "--suite", "default", *given, "--out", str(tmp_path)])
    assert seen["episodes"] == expected


def test_documented_collect_examples_write_different_files():
    """The collect examples of docs/scene-and-data.md: the single-task file is not one the suite
    example overwrites, and render-demo reads the file the single-task example wrote."""
    guide = (Path(__file__).parents[2] / "docs" / "scene-and-data.md").read_text()
    block = guide.split("## Demonstrations in LIBERO's HDF5 schema", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    single = next(line for line in block.splitlines() if line.startswith("vla-steer collect --task"))
    suite = next(line for line in block.splitlines() if line.startswith("vla-steer collect --suite"))
    single_out = Path(single.split("--out ", 1)[1].split()[0])
    suite_out = Path(suite.split("--out ", 1)[1].split()[0])
    from rollouts.collect import suite_jobs

    suite_files = {job.out for job in suite_jobs(suite_out)}
    assert single_out not in suite_files, f"{single_out} is overwritten by the suite example"
    render = next(line for line in block.splitlines() if line.startswith("vla-steer render-demo"))
    assert str(single_out) in render


# ---- report --markdown ----------------------------------------------------------------------------
def _synthetic_run(run: Path) -> dict:
    """episodes.jsonl of 4 conditions x 12 paired episodes, and its summary.json (the runner's own)."""
    from rollouts.metrics import episode_metrics
    from steering.experiment.run import write_summary

    conditions = [
        ("unsteered", "unsteered", {}, 1.0, 0.9),
        ("fast@alpha=6.0", "neurons", {"alpha": 6.0}, 0.6, 0.4),
        ("random@alpha=6.0", "random_neurons", {"alpha": 6.0}, 1.05, 0.85),
        ("open_vector@alpha=2.0", "vector", {"alpha": 2.0}, 1.1, 0.95),
    ]
    run.mkdir(parents=True)
    with open(run / "episodes.jsonl", "w") as log:
        for point, kind, params, speed, p_success in conditions:
            for i in range(12):
                rng = np.random.default_rng([i, len(point)])
                steps = rng.normal(0, 0.01 * speed, (30, 3))
                positions = np.vstack([np.zeros(3), np.cumsum(steps, axis=0)])
                log.write(
                    json.dumps(
                        {
                            "condition": point,
                            "condition_name": point.split("@")[0],
                            "condition_type": kind,
                            "params": params,
                            "task": "stove_on",
                            "style": "",
                            "episode": i,
                            "seed": i,
                            "success": bool(np.random.default_rng(i).random() < p_success)
                            if i % 5
                            else kind == "unsteered",
                            "error": None,
                            "length": 30,
                            "actions": [],
                            "eef_positions": positions.tolist(),
                            "metrics": episode_metrics(positions, np.zeros((30, 7))),
                        }
                    )
                    + "\n"
                )
    (run / "spec.json").write_text(json.dumps({"name": "synthetic", "model": "m", "seed": 0}))
    return write_summary(run)


def _cells(markdown: str) -> dict[str, list[str]]:
    rows = [line for line in markdown.splitlines() if line.startswith("| ") and not line.startswith("| condition")]
    return {cells[0]: cells[1:] for cells in ([c.strip() for c in row.strip("|").split("|")] for row in rows)}


def test_report_markdown_is_the_headline_table_with_summary_numbers(tmp_path, cli):
    import re

    run = tmp_path / "run"
    summary = _synthetic_run(run)
    code, markdown, err = cli("report", run, "--markdown", "--out", tmp_path / "table.md")
    assert code == 0, err
    assert (tmp_path / "table.md").read_text() == markdown
    header = next(line for line in markdown.splitlines() if line.startswith("| condition"))
    assert header == (
        "| condition | success (95 % CI) | displacement per step [95 % CI] | vs unsteered (paired) | "
        "success vs unsteered (McNemar) | vs matched random neurons |"
    )
    table = _cells(markdown)
    assert list(table) == ["unsteered", "fast@alpha=6.0", "random@alpha=6.0", "open_vector@alpha=2.0"]
    comps = {(c["condition"], c["baseline"]): c for c in summary["comparisons"]}
    for point, s in summary["conditions"].items():
        success, displacement, vs_unsteered, mcnemar, vs_random = table[point]
        low, high = s["success_ci95"]
        assert success == f"{s['successes']}/{s['episodes'] - s['errors']} ({low * 100:.0f}-{high * 100:.0f} %)"
        lo, hi = s["displacement_per_step_ci95"]
        assert displacement == f"{s['displacement_per_step'] * 1000:.2f} mm [{lo * 1000:.2f}, {hi * 1000:.2f}]"
        if point == "unsteered":
            assert (vs_unsteered, mcnemar, vs_random) == ("-", "-", "-")
            continue
        d, m = comps[(point, "unsteered")]["displacement_per_step"], comps[(point, "unsteered")]["success"]
        numbers = [float(x) for x in re.findall(r"[-+]?\d+\.?\d*(?:e[-+]?\d+)?", vs_unsteered)]
        assert numbers[0] == pytest.approx(d["relative_difference"] * 100, abs=0.051)
        assert numbers[1:3] == pytest.approx([c / d["mean_control"] * 100 for c in d["difference_ci95"]], abs=0.051)
        assert numbers[3] == pytest.approx(d["p_paired_t"], rel=0.05)
        assert numbers[4] == pytest.approx(d["p_adjusted"], rel=0.05)  # the family's correction
        assert numbers[5] == pytest.approx(d["cohens_dz"], abs=0.005)
        assert mcnemar.startswith(f"{m['lost']} lost, {m['gained']} gained, p = ")
        p_raw, p_adjusted = re.findall(r"= ([\d.e+-]+)", mcnemar)
        assert (float(p_raw), float(p_adjusted)) == pytest.approx((m["p_mcnemar"], m["p_adjusted"]), rel=0.05)
        if point == "fast@alpha=6.0":  # names the matched control it is compared to
            r = comps[(point, "random@alpha=6.0")]["displacement_per_step"]
            assert vs_random.startswith(f"random@alpha=6.0: {r['relative_difference'] * 100:+.1f} %")
        else:
            assert vs_random == "-"
    assert any(m["lost"] + m["gained"] for (_, b), c in comps.items() if b == "unsteered" for m in [c["success"]])
