"""What a newcomer meets at the command line: shipped checkpoints by name from any directory,
`vla-steer models`, help texts that keep their brackets, action-bin labels that agree with the
tokenizer, stage progress for `clusters`, and figure titles that fit their figures."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
VLA_STEER = Path(sys.executable).parent / "vla-steer"


def run_cli(*args: str, cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(VLA_STEER), *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


# ----- shipped checkpoints by name ------------------------------------------------------------------
def test_models_lists_the_shipped_checkpoints_with_path_and_size(tmp_path):
    from interp.models import SHIPPED_CHECKPOINTS, checkpoint_path

    done = run_cli("models", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    for name in SHIPPED_CHECKPOINTS:
        path = checkpoint_path(name)
        size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
        kind = json.loads((path / "vla_steer_tiny_vla.json").read_text())["kind"]
        line = next(line for line in done.stdout.splitlines() if line.startswith(name + " "))
        assert line.split() == [name, kind, f"{size / 1e6:.1f}", "MB", str(path)], line


def test_a_shipped_name_works_from_any_directory(tmp_path):
    from interp.models import checkpoint_path

    done = run_cli("inspect", "--model", "tiny-vla-default", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[0] == f"source          {checkpoint_path('tiny-vla-default')}"
    done = run_cli(
        "evaluate",
        "--model",
        "tiny-vla-default",
        "--task",
        "stove_on",
        "--episodes",
        "1",
        "--max-steps",
        "2",
        "--out",
        "run",
        "--quiet",
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert Path(config["model"]["path"]) == checkpoint_path("tiny-vla-default").resolve()
    # a folder of that name in the working directory takes precedence; a wrong name says what exists
    done = run_cli("inspect", "--model", "tiny-vla-defualt", cwd=tmp_path)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1
    assert "shipped checkpoints by name: tiny-vla-default, base-lm, tiny-pi05-default" in done.stderr
    # the deprecated spelling, the model as the first argument, still works: one warning line first
    done = run_cli("inspect", "tiny-vla-defualt", cwd=tmp_path)
    assert done.returncode == 2 and done.stderr.splitlines()[0].startswith("warning: `vla-steer inspect MODEL` is")
    assert done.stderr.splitlines()[1].startswith("error: model directory not found: tiny-vla-defualt")


def test_the_shipped_tiny_pi05_closes_the_drawer_by_name(tmp_path):
    """The shipped tiny pi0.5 through its lerobot-layout adapter, by name: two close_drawer episodes
    (its surest cell in benchmarks/RESULTS.md) both succeed."""
    from interp.models import checkpoint_path

    done = run_cli(
        "evaluate",
        "--model",
        "tiny-pi05-default",
        "--task",
        "close_drawer",
        "--episodes",
        "2",
        "--seed",
        "720000",
        "--max-steps",
        "200",
        "--batch",
        "2",
        "--threads",
        "1",
        "--out",
        "run",
        "--quiet",
        cwd=tmp_path,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["successes"] == 2, summary
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert Path(config["model"]["path"]) == checkpoint_path("tiny-pi05-default").resolve()


def test_resolve_model_and_spec_paths(tmp_path):
    from interp.models import checkpoint_path, resolve_model
    from steering.experiment.spec import ExperimentSpec

    assert resolve_model("base-lm") == checkpoint_path("base-lm")
    assert resolve_model("not-a-model") == Path("not-a-model")
    spec = ExperimentSpec(model="tiny-vla-default", tasks=["stove_on"], conditions=[], base_dir=str(REPO / "tests"))
    assert spec.resolve("tiny-vla-default") == str(checkpoint_path("tiny-vla-default"))
    assert spec.resolve("clusters/fast.yaml") == str(REPO / "tests" / "clusters" / "fast.yaml")
    assert spec.resolve("random") == "random"
    # a folder of that name beside the spec wins over the shipped one
    (tmp_path / "base-lm").mkdir()
    spec = ExperimentSpec(model="x", tasks=["stove_on"], conditions=[], base_dir=str(tmp_path))
    assert spec.resolve("base-lm") == str(tmp_path / "base-lm")


# ----- help texts ---------------------------------------------------------------------------------------
def _commands(group, prefix=()):
    for name, command in group.commands.items():
        if hasattr(command, "commands"):  # a group (typer's own click classes)
            yield from _commands(command, (*prefix, name))
        else:
            yield (*prefix, name), command


def test_every_help_text_keeps_its_brackets():
    """Rich reads [word] as markup and drops it; help texts escape it (\\[libero])."""
    import typer
    from typer.testing import CliRunner

    from steering.cli import app

    root = typer.main.get_command(app)
    runner = CliRunner()
    squash = lambda text: re.sub(r"[\s│╭╮╰╯─]+", "", text)  # noqa: E731  (box drawing and wrapping)
    checked = 0
    for path, command in _commands(root):
        texts = [p.help for p in command.params if getattr(p, "help", None) and "[" in p.help]
        if not texts:
            continue
        result = runner.invoke(app, [*path, "--help"], env={"COLUMNS": "120"})
        assert result.exit_code == 0, result.output
        for text in texts:
            assert squash(text.replace("\\[", "[")) in squash(result.output), (path, text)
            checked += 1
    assert checked >= 1
    result = runner.invoke(app, ["evaluate", "--help"], env={"COLUMNS": "120"})
    assert "[libero]" in result.output


# ----- action-bin labels ---------------------------------------------------------------------------------
def test_action_bin_labels_are_the_tokenizers_bins():
    from interp.adapters.inspect import inspect_model, load_adapter

    adapter = load_adapter("tiny-vla-default")
    bins = adapter.model.bins
    tokenizer = adapter.tokenizer
    ids = list(adapter.action_token_ids())
    assert len(ids) == 256
    for token_id in (ids[0], ids[1], ids[127], ids[-2], ids[-1]):
        name = tokenizer.convert_ids_to_tokens(token_id)  # <act_255> ... <act_000>
        label = adapter.describe_token(token_id)
        number, value = re.fullmatch(r"<act bin (\d+) = ([+-]\d\.\d{3})>", label).groups()
        assert int(number) == int(re.fullmatch(r"<act_(\d{3})>", name)[1]), (token_id, name, label)
        assert float(value) == pytest.approx(float(bins.decode(np.array([token_id]))[0]), abs=5e-4)
    assert adapter.describe_token(ids[0]).startswith("<act bin 255 = ")  # the first id is the top bin
    assert adapter.describe_token(ids[-1]).startswith("<act bin 0 = ")  # the last id is bin 0
    assert "(<act bin 255 = +0.996> .. <act bin 0 = -0.996>; OpenVLA's order: the last id is bin 0)" in inspect_model(
        "tiny-vla-default"
    )


def test_openvla_bin_labels_follow_openvla_digits(openvla_adapter):
    codec = openvla_adapter.action_codec
    # OpenVLA emits token vocab_end - digit, digit = np.digitize(x, 256 edges) in 1..256: bin = digit - 1
    for x in (-1.0, -0.3, 0.0, 0.55, 1.0):
        token = int(codec.encode(np.array([x]))[0])
        digit = int(np.digitize(np.clip(x, -1, 1), np.linspace(-1, 1, 256)))
        assert openvla_adapter.describe_token(token).startswith(f"<act bin {digit - 1} = ")


# ----- clusters: stage progress ----------------------------------------------------------------------------
def test_clusters_shows_its_stages_and_quiet_hides_them(llama_dir, tmp_path):
    done = run_cli(
        "clusters", "--model", str(llama_dir), "--concept", "fast", "--size", "4", "--out", "c/fast.yaml", cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr
    stages = re.split(r"[\r\n]+", done.stderr)
    for expected in (
        "clusters: loading",
        "clusters: projecting the value vectors of 2 layers",
        "clusters: semantic embeddings of 128 neurons",
        "clusters: knn selection",
        "clusters: k-means colours",
        "clusters: t-SNE of 128 neurons",
        "clusters: done",
    ):
        assert any(line.startswith(expected) for line in stages), (expected, stages)
    assert "wrote 4 neurons" in done.stdout and (tmp_path / "c" / "fast.tsne.png").is_file()
    quiet = run_cli(
        "clusters",
        "--model",
        str(llama_dir),
        "--concept",
        "fast",
        "--size",
        "4",
        "--out",
        "q.yaml",
        "--no-figure",
        "--quiet",
        cwd=tmp_path,
    )
    assert quiet.returncode == 0 and "clusters:" not in quiet.stderr, quiet.stderr


# ----- figure titles fit -------------------------------------------------------------------------------------
def _assert_titles_fit(fig) -> None:
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    box = fig.bbox
    for ax in fig.axes:
        for text in (ax.title, ax.xaxis.label, ax.yaxis.label):
            if not text.get_text():
                continue
            extent = text.get_window_extent(renderer)
            assert extent.x0 >= box.x0 - 1 and extent.x1 <= box.x1 + 1, (text.get_text(), extent, box)
            assert extent.y0 >= box.y0 - 1 and extent.y1 <= box.y1 + 1, (text.get_text(), extent, box)


@pytest.fixture
def checked_figures(monkeypatch):
    """Every figure saved through vla_steer.files.save_figure, checked before it is written."""
    import interp.token_space
    import interp.value_vectors
    from vla_steer import files

    seen = []

    def checking(fig, path, dpi=120):
        _assert_titles_fit(fig)
        seen.append(Path(path).name)
        return files.save_figure(fig, path, dpi)

    monkeypatch.setattr(interp.token_space, "save_figure", checking)
    monkeypatch.setattr(interp.value_vectors, "save_figure", checking)
    return seen


def test_tsne_and_value_vector_titles_fit_their_figures(checked_figures, llama_adapter, tmp_path):
    from interp.token_space import find_cluster, plot_tsne
    from interp.value_vectors import plot_action_fraction

    search = find_cluster(llama_adapter, "fast", "knn", size=4)
    plot_tsne(search, tmp_path / "tsne.png", max_iter=250)
    stats = {
        "per_layer": [{"layer": i, "fraction": f} for i, f in enumerate((0.42, 0.44, 0.46, 0.53))],
        "overall_fraction": 0.46,
        "top_k": 10,
        "threshold": 0.5,
    }
    plot_action_fraction(stats, tmp_path / "fraction.png")
    assert checked_figures == ["tsne.png", "fraction.png"]
