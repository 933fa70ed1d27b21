"""The findings page from real (small) runs: every point's numbers are the frontier's and the
summary's, a zero push reads as no change and no path deviation, the matched-effect read-out is a
linear interpolation, and the SAE table is the evaluations' mean and range."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image
from typer.testing import CliRunner

from interp.activations import ActivationWriter, StoreSpec
from steering.cli import app
from steering.experiment.findings import (
    PANELS_PER_ROW,
    Geometry,
    MethodPoint,
    Study,
    _geometry_line,
    at_effect,
    findings_markdown,
    frontier_panels,
    inputs_line,
    load_study,
    method_points,
    replication_pairs,
    replication_section,
    sae_quality,
    site_text,
    sources_digest,
)
from steering.experiment.frontier import draw_frontier, frontier_points, result_of
from steering.experiment.run import run_experiment
from steering.experiment.validation import load_spec
from vla_steer.files import provenance

PRESETS = Path("steering/presets/tiny-vla-default").resolve()
SAE = Path("interp/models/checkpoints/tiny-vla-default-saes/l2-instruction-topk32").resolve()
COMMON = {
    "model": "tiny-vla-default",
    "tasks": ["bowl_on_plate"],
    "episodes": 2,
    "seed": 60,
    "max_steps": 40,
    "gifs": 0,
}
SITE = {"layer": 0, "positions": "instruction", "phase": "prefill"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("findings")
    faster = str(PRESETS / "faster_L0.safetensors")  # the block-0 direction, at SITE
    comparison = {
        "name": "findings-test",
        **COMMON,
        "family": {"metrics": ["displacement_per_step", "success"], "baselines": ["unsteered"], "correction": "holm"},
        "conditions": [
            {"name": "unsteered", "type": "unsteered"},
            {
                "name": "residual",
                "type": "vector",
                "vectors": faster,
                "method": "residual",
                "alpha": [0.0, 3.0, 6.0],
                **SITE,
            },
            {
                "name": "sae",
                "type": "sae_feature",
                "sae": str(SAE),
                "feature": 254,
                "alpha": [4.0],
                "layer": 2,
                "positions": "instruction",
                "phase": "prefill",
            },
            {"name": "random", "type": "random_vector", "vectors": faster, "alpha": [6.0], "seed": 1, **SITE},
            {
                "name": "height",
                "type": "other_vector",
                "vectors": str(PRESETS / "higher_L0.safetensors"),
                "norm_of": faster,
                "alpha": [6.0],
                **SITE,
            },
        ],
    }
    prompt = {
        "name": "findings-prompt",
        **COMMON,
        "styles": ["quickly"],
        "conditions": [{"name": "unsteered", "type": "unsteered"}],
    }
    for name, spec in (("comparison", comparison), ("prompt", prompt)):
        (root / f"{name}.yaml").write_text(yaml.safe_dump(spec))
        run_experiment(load_spec(root / f"{name}.yaml"), root / name, workers=1, batch=16, quiet=True)
    return root  # a study directory: comparison/ and prompt/


def test_points_are_the_frontier_and_the_declared_family(runs):
    points, summary = method_points(load_study(runs))
    by_name = {p.point: p for p in points}
    assert (
        "prompt: quickly" in by_name and by_name["prompt: quickly"].p_adjusted is None
    )  # a reference, not in the family
    frontier = {
        f.point: f for f in frontier_points([json.loads(line) for line in (runs / "comparison/episodes.jsonl").open()])
    }
    adjusted = {c["condition"]: c["displacement_per_step"]["p_adjusted"] for c in summary["comparisons"]}
    assert summary["family"]["declared"] and summary["family"]["tests"] == 2 * len(frontier)
    for name, f in frontier.items():
        assert by_name[name].effect == pytest.approx(f.effect)
        assert by_name[name].success_retained == pytest.approx(f.success_retained, nan_ok=True)
        assert by_name[name].p_adjusted == pytest.approx(adjusted[name])
    zero = by_name["residual@alpha=0.0"]  # no push: the unsteered episodes exactly
    assert zero.effect == pytest.approx(0.0, abs=1e-9) and zero.dtw_mm == pytest.approx(0.0, abs=1e-9)
    assert by_name["residual@alpha=6.0"].dtw_mm > 0
    # grasp onset: the gripper's first close after an open, as a share of the steps, read here
    # from the recorded actions directly, paired by task and seed with unsteered
    episodes = [json.loads(line) for line in (runs / "comparison/episodes.jsonl").open()]

    def onset(actions: list) -> float:
        grip = [a[6] for a in actions]
        first_open = next(i for i, g in enumerate(grip) if g < -0.5)
        return next(i for i, g in enumerate(grip) if i > first_open and g > 0.5) / len(grip)

    control = {(e["task"], e["seed"]): onset(e["actions"]) for e in episodes if e["condition"] == "unsteered"}
    sixes = [e for e in episodes if e["condition"] == "residual@alpha=6.0"]
    shift = [100 * (onset(e["actions"]) - control[(e["task"], e["seed"])]) for e in sixes]
    assert by_name["residual@alpha=6.0"].grasp_pp == pytest.approx(np.mean(shift))
    assert zero.grasp_pp == pytest.approx(0.0, abs=1e-9)


def test_page_states_the_correction_and_every_point(runs, tmp_path):
    result = CliRunner().invoke(app, ["findings", str(runs), "--out", str(tmp_path / "findings.md")])
    assert result.exit_code == 0, result.output
    page = (tmp_path / "findings.md").read_text()
    figure = "![each model's speed frontier](figures/findings_frontier.png)\n\n"
    assert figure in page and page.replace(figure, "") == findings_markdown([runs]) and "## tiny-vla-default" in page
    with Image.open(tmp_path / "figures" / "findings_frontier.png") as image:
        assert image.size[0] > 500 and len(np.unique(np.asarray(image.convert("L")))) > 10  # a drawn figure
    assert "Holm step-down" in page and "declared in the spec" in page
    for method in ("| residual | 6 |", "| sae | 4 |", "| random | 6 |", "| height | 6 |", "| prompt: quickly |"):
        assert method in page
    assert "## Collateral at matched effect" in page and "## The answer" in page
    assert "|cos| with the other concept's direction" in page  # residual and SAE row against the height direction
    missing = CliRunner().invoke(app, ["findings", str(tmp_path), "--out", str(tmp_path / "f.md")])
    assert missing.exit_code != 0 and "no comparison/ run" in str(missing.exception)


def test_side_by_side_panels_draw_a_method_in_one_colour(runs):
    """The page's panels share a method's colour, whatever else each panel holds; controls stay grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_hex

    study = load_study(runs)
    result = result_of(study.frontier, "displacement_per_step", runs / "comparison")
    fig, axes = plt.subplots(1, 2)
    draw_frontier(axes[0], result, colors={"residual": "#123456"})
    draw_frontier(
        axes[1], {**result, "points": result["points"][::-1]}, colors={"residual": "#123456", "sae": "#abcdef"}
    )
    for ax in axes:
        handles, labels = ax.get_legend_handles_labels()
        color = {label: to_hex(h.lines[0].get_color()) for h, label in zip(handles, labels) if hasattr(h, "lines")}
        assert color["residual"] == "#123456" and color["random"] == "#777777"
    assert color["sae"] == "#abcdef"
    plt.close(fig)


def test_a_study_inside_an_expert_is_headed_and_sited_by_it():
    """Two studies of one model at two sites get two headings; an expert's site names its steps."""

    def study(condition: dict) -> Study:
        spec = {"conditions": [{"type": "unsteered"}, {"type": "vector", **condition}]}
        return Study(Path("s"), spec, {"name": "tiny-pi05-default"}, {}, [], [])

    action = study({"layer": 1, "positions": "all", "expert": "action", "steps": "all"})
    knowledge = study(SITE)
    assert (action.title, knowledge.title) == ("tiny-pi05-default, action expert", "tiny-pi05-default")
    assert (
        site_text(action.site) == "the action expert's residual after block 1, all chunk positions, denoising steps all"
    )
    assert site_text(knowledge.site) == "the residual after block 0, instruction positions, prefill"


def point(effect: float, success: float, height: float, dtw: float) -> MethodPoint:
    return MethodPoint(
        point=f"m@{effect}",
        method="m",
        type="vector",
        alpha=effect,
        pairs=30,
        effect=effect,
        effect_ci=(effect - 1, effect + 1),
        p_adjusted=0.01,
        significant=True,
        success_retained=success,
        success_ci=(success - 0.1, success + 0.1),
        height_cm=height,
        height_ci=(height - 1, height + 1),
        dtw_mm=dtw,
        dtw_ci=(dtw - 2, dtw + 2),
        control=False,
    )


def test_matched_effect_is_a_linear_interpolation():
    points = [point(50.0, 0.5, 3.0, 30.0), point(-10.0, 1.0, 0.0, 5.0), point(10.0, 0.9, 1.0, 10.0)]
    effects, success, height, dtw = (np.array(v) for v in ([-10, 10, 50], [1.0, 0.9, 0.5], [0, 1, 3], [5, 10, 30]))
    for target in (-10.0, 0.0, 20.0, 40.0):
        read = at_effect(points, target)
        assert read["success_retained"] == pytest.approx(np.interp(target, effects, success))
        assert read["height_cm"] == pytest.approx(np.interp(target, effects, height))
        assert read["dtw_mm"] == pytest.approx(np.interp(target, effects, dtw))
        assert read["success_ci"][0] == pytest.approx(np.interp(target, effects, success - 0.1))
    assert at_effect(points, 60.0) is None and at_effect(points, -30.0) is None
    # not monotone in alpha: the bracket of neighbouring alphas reached with the smaller push is read
    bent = [point(0.0, 1.0, 0.0, 0.0), point(10.0, 0.8, 1.0, 4.0), point(20.0, 0.2, 2.0, 8.0)]
    bent[1].effect, bent[2].effect = 30.0, 10.0  # alpha 10 overshoots to +30 %, alpha 20 falls back to +10 %
    read = at_effect(bent, 20.0)
    assert read["between"] == (bent[0].point, bent[1].point)
    assert read["success_retained"] == pytest.approx(np.interp(20.0, [0.0, 30.0], [1.0, 0.8]))


def test_sae_table_is_mean_and_range_over_seeds(tmp_path):
    values = {0: 0.7, 1: 0.8, 2: 0.9}
    for seed, ev in values.items():
        data = {
            "metrics": {"explained_variance": ev, "l0": 32.0, "dead_fraction": 0.1 * seed},
            "pca": {"matched_explained_variance": 0.99},
            "action_fidelity": {"recovered_vs_mean": 0.5 + seed / 10},
        }
        (tmp_path / f"encoder_s{seed}.json").write_text(json.dumps(data))
    (tmp_path / "notes.json").write_text("{}")  # not an evaluation: ignored
    quality = sae_quality(tmp_path)["encoder"]
    assert quality["explained variance"] == pytest.approx(list(values.values()))
    assert np.mean(quality["dead share"]) == pytest.approx(0.1) and not any(math.isnan(v) for v in quality["L0"])


def test_geometry_counts_a_feature_and_its_decoded_row_as_one_direction():
    """The rank correlation of |cos| with the off-target change runs over distinct directions: an SAE
    feature and its decoded direction (the same decoder row) are one point, and two points are too
    few to test; with three distinct ones it is Spearman's rho of the first of each group."""
    from scipy import stats

    rng = np.random.default_rng(0)
    row, residual, probe = (rng.normal(size=16) for _ in range(3))
    geometry = Geometry(
        {"residual": residual, "sae": row, "sae_decoded": 2.5 * row},
        {"residual": 0.04, "sae": 0.19, "sae_decoded": 0.19},
    )
    read = {(m, 20.0): {"height_cm": h, "height_ci": (h - 1, h + 1)} for m, h in (("residual", 1.8), ("sae", -3.7))}
    read[("sae_decoded", 20.0)] = {"height_cm": -3.3, "height_ci": (-4.0, -2.0)}
    assert geometry.distinct(["sae_decoded", "residual", "sae"]) == [["residual"], ["sae", "sae_decoded"]]
    line = _geometry_line(read, geometry)
    assert "sae and sae_decoded: one direction" in line
    assert "2 distinct direction(s) reach +20 %: too few" in line and "Rank correlation" not in line
    geometry.directions["probe"], geometry.cosines["probe"] = probe, 0.50
    read[("probe", 20.0)] = {"height_cm": 0.5, "height_ci": (0.0, 1.0)}
    expected = stats.spearmanr([0.50, 0.04, 0.19], [0.5, 1.8, 3.7]).statistic
    assert f"over these 3 directions: {expected:+.2f}." in _geometry_line(read, geometry)


def test_inputs_line_names_each_store_and_the_files_it_was_made_of(tmp_path):
    """Each store's source files, read back from its HDF5 attributes, digested by name and content:
    the same files in another folder give the same digest, one changed byte another."""

    def store(path: Path, sources: list[Path]) -> None:
        spec = StoreSpec(4, "float32", "tiny", 1, "model.layers.1.output", "instruction")
        with ActivationWriter(path, spec, overwrite=True, provenance=provenance(sources)) as writer:
            writer.append(np.ones((2, 4), np.float32), episode=0, step=0, position=np.arange(2))

    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        for name, text in (("x.hdf5", b"demo x"), ("y.hdf5", b"demo y")):
            (tmp_path / folder / name).write_bytes(text)
    (tmp_path / "acts").mkdir()
    store(tmp_path / "acts" / "vla.h5", [tmp_path / "a" / "x.hdf5", tmp_path / "a" / "y.hdf5"])
    store(tmp_path / "acts" / "heldout.h5", [tmp_path / "b" / "y.hdf5", tmp_path / "b" / "x.hdf5"])
    expected = hashlib.sha256(
        b"".join(
            f"{n}\0{hashlib.sha256(t).hexdigest()}\n".encode()
            for n, t in (("x.hdf5", b"demo x"), ("y.hdf5", b"demo y"))
        )
    ).hexdigest()
    line = inputs_line(tmp_path / "acts")
    assert f"heldout.h5 2 file(s) `{expected[:12]}`, vla.h5 2 file(s) `{expected[:12]}`." in line
    assert sources_digest({"x.hdf5": "0" * 64}) != sources_digest({"x.hdf5": "1" + "0" * 63})
    assert inputs_line(tmp_path / "none") is None


def test_a_replication_pairs_one_recipe_on_two_weights_point_by_push():
    """Studies with the same site and tasks on other weights are paired (one with a method more
    too); their points are matched by method and the rank of the alpha (push k), and a pair whose
    intervals do not overlap is named as a disagreement."""
    spec = {
        "tasks": ["stove_on"],
        "conditions": [
            {"name": "unsteered", "type": "unsteered"},
            {"name": "m", "type": "vector", "alpha": [1, 2], **SITE},
        ],
    }
    a = Study(Path("a"), spec, {"name": "seed0", "weights_sha256": "a" * 64}, {}, [], [])
    b = Study(Path("b"), spec, {"name": "seed1", "weights_sha256": "b" * 64}, {}, [], [])
    more = {**spec, "conditions": [*spec["conditions"], {"name": "extra", "type": "vector", "alpha": [1], **SITE}]}
    same = Study(Path("c"), more, {"name": "seed0 again", "weights_sha256": "a" * 64}, {}, [], [])
    other_site = Study(
        Path("d"), {**spec, "tasks": ["open_drawer"]}, {"name": "x", "weights_sha256": "d" * 64}, {}, [], []
    )
    pairs = replication_pairs([a, b, same, other_site])
    assert [(x.name, y.name) for x, y in pairs] == [("seed0", "seed1"), ("seed1", "seed0 again")]
    points_a = [point(10.0, 1.0, 0.0, 1.0), point(40.0, 0.9, 0.0, 1.0)]
    points_b = [
        replace(points_a[0], alpha=3.0, effect=10.5),
        replace(points_a[1], alpha=6.0, effect=20.0, effect_ci=(18.0, 22.0)),
    ]
    lines, answer = replication_section(a, points_a, b, points_b)
    rows = [line for line in lines if line.startswith("| m |")]
    assert rows[0].startswith("| m | 1 | 10 / 3 |") and rows[0].endswith("| yes |")
    assert rows[1].startswith("| m | 2 | 40 / 6 |") and rows[1].endswith("| **no** |")
    assert answer.endswith("1 of 2 points agree (overlapping speed-change intervals); they disagree at m push 2.")


def test_three_studies_draw_two_panels_a_row(runs, tmp_path):
    study = load_study(runs)
    with Image.open(frontier_panels([study] * 3, tmp_path / "f.png")) as image:
        width, height = image.size
    one_row = 3 * 9.5 / 5.5  # what three panels in one row would be
    assert PANELS_PER_ROW == 2 and width / height < one_row / 2  # two rows of two panels (one left blank)


def test_a_functional_run_adds_its_section_figure_and_answer(runs, functional_run, tmp_path):
    """`findings --functional RUN` reads the run's functional.json (written by `vla-steer functional`):
    its section with the run's own figure copied beside the page, and its answer; without the JSON it
    stops before writing anything."""
    page = tmp_path / "findings.md"
    refused = CliRunner().invoke(app, ["findings", str(runs), "--functional", str(functional_run), "--out", str(page)])
    assert refused.exit_code != 0 and "run `vla-steer functional" in str(refused.exception) and not page.exists()
    assert CliRunner().invoke(app, ["functional", str(functional_run)]).exit_code == 0
    done = CliRunner().invoke(app, ["findings", str(runs), "--functional", str(functional_run), "--out", str(page)])
    assert done.exit_code == 0, done.output
    text = page.read_text()
    model = f"{functional_run.name}-residual"  # the fixture's run records no model; its one method
    heading = f"## Functional entanglement: {model}\n\n![{model}: |cos| beside the interference]"
    assert heading in text and f"--functional {functional_run}" in text
    copied = tmp_path / "figures" / f"findings_functional_{model}.png"
    assert copied.read_bytes() == (functional_run / "functional.png").read_bytes()
    answers = text.split("## The answer")[1]
    assert f"**Does |cos| predict functional interference ({model}, residual directions)?**" in answers
