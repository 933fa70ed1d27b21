"""`vla-steer value-vectors`, `clusters` and `probe-steer` on a saved tiny Llama directory, run in
process through the CLI's entry point (files read back with json / yaml, errors as one line)."""
from __future__ import annotations

import json

import pytest
import yaml

from steering.cli import main


def _run(argv: list[str]) -> int:
    try:
        main(argv)
    except SystemExit as done:
        return int(done.code or 0)
    return 0


def test_value_vectors_then_clusters(llama_dir, tmp_path, capsys) -> None:
    vv = tmp_path / "vv"
    assert _run(["value-vectors", str(llama_dir), "--top-k", "10", "--out", str(vv), "--quiet"]) == 0
    rows = [json.loads(line) for line in (vv / "top_tokens.jsonl").read_text().splitlines()]
    assert len(rows) == 2 * 64 and len(rows[0]["token_ids"]) == 10
    assert json.loads((vv / "action_token_fraction.json").read_text())["overall_fraction"] == 0.0  # a text LM
    out = tmp_path / "clusters" / "fast.yaml"
    argv = ["clusters", str(llama_dir), "--concept", "fast", "--method", "knn", "--size", "10", "--layers", "full",
            "--seed", "0", "--out", str(out), "--no-figure", "--top-tokens", str(vv)]
    assert _run(argv) == 0
    cluster = yaml.safe_load(out.read_text())
    assert cluster["concept"] == "fast" and len(cluster["neurons"]) == 10
    assert cluster["model"]["source"] == str(llama_dir)
    random = tmp_path / "clusters" / "random.yaml"
    assert _run(["clusters", str(llama_dir), "--method", "random", "--like", str(out), "--out", str(random),
                 "--no-figure"]) == 0
    assert len(yaml.safe_load(random.read_text())["neurons"]) == 10
    capsys.readouterr()


@pytest.mark.parametrize("argv, message", [
    (["clusters", "{model}", "--concept", "fsat", "--out", "{tmp}/x.yaml", "--no-figure"], "nearest tokens: fast"),
    (["clusters", "{model}", "--concept", "fast", "--layers", "0-4", "--out", "{tmp}/x.yaml"], "layer 2 out of range"),
    (["value-vectors", "{model}", "--layers", "1,9", "--out", "{tmp}/vv"], "layer 9 out of range"),
])
def test_bad_input_is_one_line_and_exit_2(llama_dir, tmp_path, capsys, argv, message) -> None:
    argv = [a.format(model=llama_dir, tmp=tmp_path) for a in argv]
    assert _run(argv) == 2
    err = capsys.readouterr().err  # transformers' weight-loading bar may precede the error line
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and message in errors[0] and "Traceback" not in err


def test_probe_steer_needs_a_policy_that_acts(llama_dir, demo_file, tmp_path, capsys) -> None:
    clusters = tmp_path / "fast.yaml"
    assert _run(["clusters", str(llama_dir), "--concept", "fast", "--size", "4", "--out", str(clusters),
                 "--no-figure"]) == 0
    capsys.readouterr()
    argv = ["probe-steer", str(llama_dir), "--clusters", str(clusters), "--alpha", "6", "--demos", str(demo_file),
            "--out", str(tmp_path / "probe"), "--quiet"]
    assert _run(argv) == 2
    assert "text-only language model" in capsys.readouterr().err
