"""`vla-steer value-vectors`, `clusters` and `probe-steer` on a saved tiny Llama directory, run in
process through the CLI's entry point (files read back with json / yaml, errors as one line)."""

from __future__ import annotations

import json

import pytest
import yaml


def test_value_vectors_then_clusters(llama_dir, tmp_path, cli) -> None:
    vv = tmp_path / "vv"
    assert cli("value-vectors", "--model", llama_dir, "--top-k", "10", "--out", vv, "--quiet").code == 0
    rows = [json.loads(line) for line in (vv / "top_tokens.jsonl").read_text().splitlines()]
    assert len(rows) == 2 * 64 and len(rows[0]["token_ids"]) == 10
    assert json.loads((vv / "action_token_fraction.json").read_text())["overall_fraction"] == 0.0  # a text LM
    out = tmp_path / "clusters" / "fast.yaml"
    argv = [
        "clusters",
        "--model",
        str(llama_dir),
        "--concept",
        "fast",
        "--method",
        "knn",
        "--size",
        "10",
        "--layers",
        "full",
        "--seed",
        "0",
        "--out",
        str(out),
        "--no-figure",
        "--top-tokens",
        str(vv),
    ]
    assert cli(*argv).code == 0
    cluster = yaml.safe_load(out.read_text())
    assert cluster["concept"] == "fast" and len(cluster["neurons"]) == 10
    assert cluster["model"]["source"] == str(llama_dir)
    random = tmp_path / "clusters" / "random.yaml"
    assert (
        cli("clusters", "--model", llama_dir, "--method", "random", "--like", out, "--out", random, "--no-figure").code
        == 0
    )
    assert len(yaml.safe_load(random.read_text())["neurons"]) == 10


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["clusters", "--model", "{model}", "--concept", "fsat", "--out", "{tmp}/x.yaml", "--no-figure"],
            "nearest tokens: fast",
        ),
        (
            ["clusters", "--model", "{model}", "--concept", "fast", "--layers", "0-4", "--out", "{tmp}/x.yaml"],
            "layer 2 out of range",
        ),
        (["value-vectors", "--model", "{model}", "--layers", "1,9", "--out", "{tmp}/vv"], "layer 9 out of range"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(llama_dir, tmp_path, cli, argv, message) -> None:
    code, _, err = cli(*(a.format(model=llama_dir, tmp=tmp_path) for a in argv))
    assert code == 2  # transformers' weight-loading bar may precede the error line
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and message in errors[0] and "Traceback" not in err


def test_probe_steer_needs_a_policy_that_acts(llama_dir, demo_file, tmp_path, cli) -> None:
    clusters = tmp_path / "fast.yaml"
    assert (
        cli("clusters", "--model", llama_dir, "--concept", "fast", "--size", "4", "--out", clusters, "--no-figure").code
        == 0
    )
    code, _, err = cli(
        "probe-steer",
        "--model",
        llama_dir,
        "--clusters",
        clusters,
        "--alpha",
        "6",
        "--demos",
        demo_file,
        "--out",
        tmp_path / "probe",
        "--quiet",
    )
    assert code == 2 and "text-only language model" in err
