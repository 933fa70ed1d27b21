"""The closed-loop frontier on a real (short) experiment with the shipped tiny VLA: a residual
direction swept over alpha, alpha 0 included (a no-op, so its point must sit exactly at (0, 1)),
and a same-norm random direction. Effects and success retained are recomputed from the episodes'
end-effector paths and outcomes, independently of rollouts.metrics."""

import json
import math

import numpy as np
import pytest
import yaml
from PIL import Image

from rollouts.runner import read_episodes
from steering.cli import app
from steering.experiment.frontier import (
    frontier_markdown,
    frontier_points,
    has_sweep,
    run_frontier,
)
from steering.experiment.report import build_report, markdown_report
from steering.experiment.run import run_experiment
from steering.experiment.validation import load_spec
from vla_steer.errors import VlaSteerError

PRESET = "steering/presets/tiny-vla-default/faster_L0.safetensors"  # the block-0 direction
ALPHAS = [-6.0, 0.0, 6.0]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from pathlib import Path

    root = tmp_path_factory.mktemp("frontier")
    vectors = str(Path(PRESET).resolve())
    site = {"vectors": vectors, "method": "residual", "layer": 0, "positions": "instruction", "phase": "prefill"}
    spec = {
        "name": "frontier-test",
        "model": "tiny-vla-default",
        "tasks": ["stove_on"],
        "episodes": 2,
        "seed": 40,
        "max_steps": 30,
        "gifs": 0,
        "conditions": [
            {"name": "unsteered", "type": "unsteered"},
            {"name": "faster", "type": "vector", "alpha": ALPHAS, **site},
            {"name": "random", "type": "random_vector", "alpha": [6.0], "seed": 1, **site},
        ],
    }
    (root / "spec.yaml").write_text(yaml.safe_dump(spec))
    run_experiment(load_spec(root / "spec.yaml"), root / "run", workers=1, batch=16, quiet=True)
    return root / "run"


def test_summary_and_tables_state_the_correction(run):
    """The run's spec declares no family: the default one (displacement and success of every
    comparison, Holm) is recorded, and each adjusted p equals Holm's computed from the raw ones."""
    summary = json.loads((run / "summary.json").read_text())
    family = summary["family"]
    assert family["correction"] == "holm" and not family["declared"]
    tests = [(c, m) for c in summary["comparisons"] for m in ("displacement_per_step", "success")]
    assert family["tests"] == len(tests) == 2 * len(summary["comparisons"])
    tested_by = {"paired_t": "p_paired_t", "wilcoxon": "p_wilcoxon"}  # the test each comparison states
    raw = [c[m]["p_mcnemar"] if m == "success" else c[m].get(tested_by.get(c[m]["test"]), math.nan) for c, m in tests]
    raw = [p if math.isfinite(p) else 1.0 for p in raw]
    m = len(raw)
    order = sorted(range(m), key=lambda i: raw[i])
    expected, running = {}, 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * raw[i]))
        expected[i] = running
    assert [c[name]["p_adjusted"] for c, name in tests] == pytest.approx([expected[i] for i in range(m)])
    table = markdown_report(run)
    assert "Holm step-down" in table and "p_adj = " in table
    points = json.loads((run / "frontier.json").read_text())["points"] if (run / "frontier.json").exists() else None
    assert points is None or all("p_adjusted" in p for p in points)


def _displacement_per_step(episode: dict) -> float:
    path = np.asarray(episode["eef_positions"], dtype=np.float64)
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum() / len(episode["actions"]))


def test_points_match_the_episodes(run):
    episodes = list(read_episodes(run))
    points = {p.point: p for p in frontier_points(episodes)}
    assert sorted(points) == ["faster@alpha=-6.0", "faster@alpha=0.0", "faster@alpha=6.0", "random@alpha=6.0"]
    control = {e["episode"]: e for e in episodes if e["condition"] == "unsteered"}
    for name, point in points.items():
        treated = [e for e in episodes if e["condition"] == name]
        base = [_displacement_per_step(control[e["episode"]]) for e in treated]
        diffs = [_displacement_per_step(e) - b for e, b in zip(treated, base)]
        assert point.effect == pytest.approx(
            100 * np.mean(diffs) / np.mean(base), rel=1e-3, abs=1e-2
        )  # paths are stored rounded
        wins = sum(e["success"] for e in treated)
        assert point.success_retained == pytest.approx(
            wins / sum(control[e["episode"]]["success"] for e in treated)
            if any(c["success"] for c in control.values())
            else np.nan,
            nan_ok=True,
        )
        assert point.control == (name.startswith("random"))
    assert points["faster@alpha=0.0"].effect == 0.0 and not points["faster@alpha=0.0"].significant
    assert points["faster@alpha=6.0"].effect != 0.0  # the direction moves the robot at all


def test_cli_writes_figure_table_and_json(run):
    from typer.testing import CliRunner

    result = CliRunner().invoke(app, ["frontier", str(run)])
    assert result.exit_code == 0, result.output
    printed = result.output
    assert printed.count("| faster |") == len(ALPHAS) and "| random |" in printed
    saved = json.loads((run / "frontier.json").read_text())
    assert [p["alpha"] for p in saved["points"] if p["method"] == "faster"] == ALPHAS
    with Image.open(run / "frontier.png") as image:
        assert image.size[0] > 500 and len(np.unique(np.asarray(image.convert("L")))) > 10  # a drawn figure
    table = frontier_markdown(run / "frontier.json").splitlines()
    assert "Holm" in table[0] and table[2].startswith("| method |")
    one = CliRunner().invoke(app, ["frontier", str(run), "--task", "stove_on"])
    assert one.exit_code == 0 and (run / "frontier_stove_on.png").is_file()
    assert json.loads((run / "frontier_stove_on.json").read_text())["points"] == saved["points"]  # one task here
    other = CliRunner().invoke(app, ["frontier", str(run), "--task", "open_drawer"])
    assert other.exit_code != 0 and "its tasks: stove_on" in str(other.exception)


def test_report_has_a_frontier_section(run):
    assert has_sweep(list(read_episodes(run)))
    text = build_report(run).read_text()
    assert "Frontier: target effect vs success retained" in text
    assert text.count("faster</td>") >= len(ALPHAS)  # a row per alpha (stove_on: no carry table)
    assert "faster@alpha=0.0" in markdown_report(run)  # a no-op point (all differences 0) renders too


def test_a_run_without_unsteered_is_refused(run):
    episodes = [e for e in read_episodes(run) if e["condition"] != "unsteered"]
    with pytest.raises(VlaSteerError, match="no 'unsteered' episodes"):
        frontier_points(episodes)
    with pytest.raises(VlaSteerError, match="--metric 'speed'"):
        run_frontier(run, "speed")
