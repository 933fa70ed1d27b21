"""Functional entanglement read off a run: effects on each read-out's own tasks, paired by seed,
corrected as one family, normalised by the read-out's own effect, beside the directions' |cos|."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
from safetensors.numpy import load_file
from scipy import stats

from interp.adapters.inspect import load_adapter
from interp.models import checkpoint_path
from interp.token_space import find_cluster, save_cluster
from steering.experiment.findings import functional_section, methods_compared
from steering.experiment.functional import functional_entanglement, load_functional
from steering.vectors import load_vectors
from vla_steer.errors import VlaSteerError


def _rows(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]


def _paired(run: Path, name: str, metric: str, tasks: tuple[str, ...]) -> np.ndarray:
    """Steered minus unsteered, by hand, in (task, episode) order."""
    rows = _rows(run)
    value = {(r["condition_name"], r["task"], r["episode"]): r["metrics"][metric] for r in rows}
    keys = sorted((r["task"], r["episode"]) for r in rows if r["condition"] == "unsteered" and r["task"] in tasks)
    return np.array([value[name, t, e] - value["unsteered", t, e] for t, e in keys])


def test_each_read_out_is_read_on_its_own_tasks_and_normalised_by_its_own_effect(functional_run: Path) -> None:
    run = functional_run
    result = functional_entanglement(run)
    cells = {(c["steered"], c["readout"]): c for c in result["cells"]}
    assert result["concepts"] == ["faster", "higher", "open"] and result["alphas"] == {"residual": [2.0]}
    assert result["correction"] == {"method": "holm", "tests": 9}
    significant = {key for key, cell in cells.items() if cell["significant"]}
    assert significant == {("faster", "faster"), ("higher", "higher"), ("open", "open"), ("higher", "faster")}
    # speed is read on both tasks, as a share of the unsteered mean; the carry height on the bowl task
    tasks = ("close_drawer", "bowl_behind_plate")  # the fixture's two
    episodes = sum(1 for r in _rows(run) if r["condition"] == "unsteered") // len(tasks)
    speed = _paired(run, "faster", "displacement_per_step", tasks)
    assert cells["faster", "faster"]["pairs"] == len(speed) == 2 * episodes
    unsteered = [r["metrics"]["displacement_per_step"] for r in _rows(run) if r["condition"] == "unsteered"]
    unsteered_mean = np.mean(unsteered)
    assert cells["faster", "faster"]["effect"] == pytest.approx(100 * speed.mean() / unsteered_mean)
    carry = _paired(run, "higher", "peak_carry_height", ("bowl_behind_plate",))
    assert cells["higher", "higher"]["effect"] == pytest.approx(100 * carry.mean())  # cm
    # the drawer moved under 'higher' only on the bowl task, where the drawer is not read
    assert cells["higher", "open"]["effect"] == 0.0 and cells["higher", "open"]["pairs"] == episodes
    ratios = {(n["steered"], n["readout"]): n for n in result["normalised"]}
    by_hand = _paired(run, "higher", "displacement_per_step", tasks).mean() / speed.mean()
    assert ratios["higher", "faster"]["value"] == pytest.approx(by_hand)
    low, high = ratios["higher", "faster"]["ci95"]
    assert low < 0.5 < high and ratios["faster", "faster"]["value"] == pytest.approx(1.0)
    # geometry: the files' directions, compared by hand
    spec = json.loads((run / "spec.json").read_text())
    files = {c["name"]: Path(spec["base_dir"]) / c["vectors"] for c in spec["conditions"]}
    directions = {n: load_vectors(f).methods["residual"].direction for n, f in files.items()}
    for score in result["geometry"]["residual"]:
        a, b = (np.asarray(directions[n], dtype=np.float64) for n in score["pair"])
        assert score["E"] == pytest.approx(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), abs=1e-6)
    # the files, read back
    assert json.loads((run / "functional.json").read_text())["correction"]["tests"] == 9
    assert "holm across 9 tests" in (run / "functional.md").read_text()
    assert matplotlib.image.imread(run / "functional.png").ndim == 3


def test_a_run_without_concepts_or_unsteered_is_refused(functional_run: Path) -> None:
    run = functional_run
    rows = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    (run / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows if r["condition"] != "unsteered"))
    with pytest.raises(VlaSteerError, match="no 'unsteered' episodes"):
        functional_entanglement(run)
    (run / "episodes.jsonl").write_text(
        "".join(json.dumps(r) + "\n" for r in rows if r["condition_name"] in ("unsteered", "faster"))
    )
    with pytest.raises(VlaSteerError, match="at least two of faster, higher, open, on, front"):
        functional_entanglement(run)


def test_the_findings_page_answers_from_the_written_result_and_refuses_a_stale_one(functional_run: Path) -> None:
    run = functional_run
    """The page's answer is the rule applied to the run's own |cos| and interference (Spearman by
    hand), and a run that gained an episode since `functional` read it is refused."""
    result = functional_entanglement(run)
    cos = {frozenset(g["pair"]): g["E"] for g in result["geometry"]["residual"]}
    cross = [n for n in result["normalised"] if n["steered"] != n["readout"] and np.isfinite(n["value"])]
    rho, p = stats.spearmanr(
        [cos[frozenset((n["steered"], n["readout"]))] for n in cross], [abs(n["value"]) for n in cross]
    )
    lines, (answer,) = functional_section(load_functional(run))
    assert lines[0] == f"## Functional entanglement: {run.name}-residual" and "holm across 9 tests" in "\n".join(lines)
    verdict = "Yes" if rho > 0 and p < 0.05 else "No"
    assert f"{verdict}: at alpha 2, Spearman {rho:+.2f} (p {p:.2g})" in answer
    assert f"over the {len(cross)} ordered pairs" in answer
    assert "The largest: steering higher moves faster's read-out" in answer  # the interference built in
    with (run / "episodes.jsonl").open("a") as log:
        log.write((run / "episodes.jsonl").read_text().splitlines()[0] + "\n")
    with pytest.raises(VlaSteerError, match="rerun `vla-steer functional"):
        load_functional(run)


def test_a_second_method_in_the_run_is_its_own_matrix_in_one_family(functional_methods_run: Path) -> None:
    """Conditions named <method>:<concept> form their own matrix, normalised by their own method's
    effects, with |cos| of the directions their spec names; every method's cells are one Holm family."""
    run = functional_methods_run
    result = functional_entanglement(run)
    assert result["methods"] == ["residual", "alt"] and result["concepts_by_method"]["alt"] == ["faster", "higher"]
    assert result["correction"]["tests"] == 9 + 2 * 3  # residual 3 x 3, alt 2 steered x 3 read-outs
    cells = {(c["method"], c["steered"], c["readout"]): c for c in result["cells"]}
    speed = _paired(run, "alt:faster", "displacement_per_step", ("close_drawer", "bowl_behind_plate"))
    unsteered = np.mean([r["metrics"]["displacement_per_step"] for r in _rows(run) if r["condition"] == "unsteered"])
    assert cells["alt", "faster", "faster"]["effect"] == pytest.approx(100 * speed.mean() / unsteered)
    assert cells["alt", "faster", "faster"]["significant"] and cells["alt", "higher", "higher"]["effect"] < -3
    # alt's ratios divide by alt's own effects (both kept, one the wrong way), never the residual's
    ratios = {(n["method"], n["steered"], n["readout"]): n for n in result["normalised"]}
    assert {key[1:] for key in ratios if key[0] == "alt"} == {
        (a, b) for a in ("faster", "higher") for b in ("faster", "higher")
    }
    carry = _paired(run, "alt:higher", "peak_carry_height", ("bowl_behind_plate",)).mean()
    assert ratios["alt", "faster", "higher"]["value"] == pytest.approx(
        _paired(run, "alt:faster", "peak_carry_height", ("bowl_behind_plate",)).mean() / carry
    )
    by_hand = _paired(run, "alt:higher", "displacement_per_step", ("close_drawer", "bowl_behind_plate")).mean()
    assert ratios["alt", "higher", "faster"]["value"] == pytest.approx(by_hand / speed.mean())
    # alt's |cos| is between the files its conditions name (slower's and faster's directions)
    (score,) = result["geometry"]["alt"]
    base = Path(json.loads((run / "spec.json").read_text())["base_dir"])
    a, b = (
        np.asarray(load_vectors(base / f).methods["residual"].direction, np.float64)
        for f in ("slower.safetensors", "faster.safetensors")
    )
    assert score["E"] == pytest.approx(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), abs=1e-6)
    text = (run / "functional.md").read_text()
    assert "### Method: alt" in text and "| alt | 2 | 1 of 2 (faster); the wrong way: higher |" in text
    lines, answers = functional_section(load_functional(run))
    assert lines[0] == f"## Functional entanglement: {run.name}-residual-alt" and len(answers) == 2
    assert "alt directions)?** Not testable here" in answers[1]  # two ordered pairs: too few to rank
    compared = "\n".join(methods_compared([load_functional(run)]))
    assert f"| {run.name}: residual | 2 | 3 of 3 (faster, higher, open) |" in compared  # the run records no model
    assert f"| {run.name}: alt | 2 | 1 of 2 (faster); the wrong way: higher |" in compared


def test_a_cluster_method_takes_its_geometry_from_its_neurons_value_vectors(functional_run: Path, tmp_path) -> None:
    """neurons conditions (a token-space cluster set to alpha) named cluster:<concept> are a method of
    their own; their |cos| is between the sums of the clusters' value vectors, here read straight from
    the weights file (down_proj's columns)."""
    adapter = load_adapter("tiny-vla-default")
    words = {"faster": "fast,quickly", "higher": "high,up"}
    clusters = {c: find_cluster(adapter, w, size=6).cluster for c, w in words.items()}
    for concept, cluster in clusters.items():
        save_cluster(cluster, tmp_path / f"{concept}.yaml")
    rows = [json.loads(line) for line in (functional_run / "episodes.jsonl").read_text().splitlines()]
    added = [
        {**row, "condition": f"cluster:{c}@alpha=6", "condition_name": f"cluster:{c}", "condition_type": "neurons"}
        | {"params": {"alpha": 6, "clusters": f"{c}.yaml"}}
        for row in rows
        if row["condition"] == "unsteered"
        for c in words
    ]
    with (functional_run / "episodes.jsonl").open("a") as log:
        log.write("".join(json.dumps(row) + "\n" for row in added))
    spec = json.loads((functional_run / "spec.json").read_text())
    spec["model"] = "tiny-vla-default"
    spec["conditions"] += [
        {"name": f"cluster:{c}", "type": "neurons", "clusters": str(tmp_path / f"{c}.yaml"), "alpha": [6]}
        for c in words
    ]
    (functional_run / "spec.json").write_text(json.dumps(spec))
    result = functional_entanglement(functional_run)
    assert result["methods"] == ["residual", "cluster"]
    assert result["concepts_by_method"]["cluster"] == ["faster", "higher"]
    weights = load_file(str(checkpoint_path() / "model.safetensors"))
    d_ffn = adapter.d_ffn

    def written(cluster) -> np.ndarray:
        total = np.zeros(adapter.d_model)
        for flat in cluster.flat_indices:
            layer, neuron = divmod(flat, d_ffn)
            total += weights[f"language_model.model.layers.{layer}.mlp.down_proj.weight"][:, neuron]
        return total

    a, b = written(clusters["faster"]), written(clusters["higher"])
    (score,) = result["geometry"]["cluster"]
    assert score["E"] == pytest.approx(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), abs=1e-5)
    assert score["ci95"][0] == pytest.approx(score["ci95"][1])  # a fixed direction: nothing to resample
