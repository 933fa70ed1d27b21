"""Bad inputs get one line, exit code 2 and no traceback, and leave nothing behind.

One table of CLI invocations (run in-process through `steering.cli.main`, the console script's
entry point), each with the fragment its one-line message must contain; then the spec validation
on its own (a valid spec with every condition kind passes), a run whose every episode crashed (exit
1: the input was fine, the run failed), and the sharded collection that merges into one file and
removes its shards.

Everything is built once per session on micro sizes: a 2-layer, 32-wide tiny VLA (random weights,
the shipped tokenizer), vectors and SAEs of its width and of a wrong one, clusters for it and for
another model, a small activation store.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import shutil
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

TESTS = Path(__file__).resolve().parent
D_MODEL, N_LAYERS, D_FFN, WRONG = 32, 2, 64, 16


def _load(name: str, path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_models = _load("_bad_inputs_models_conftest", TESTS / "models" / "conftest.py")
_sae = _load("_bad_inputs_sae_conftest", TESTS / "sae" / "conftest.py")


# ----- fixtures ----------------------------------------------------------------------------------
@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """2 shared cores: each model load recomputes its golden outputs, far faster on one thread."""
    with _sae.one_thread():
        yield


@pytest.fixture(scope="session")
def fx(tmp_path_factory) -> dict[str, Path]:
    """Valid inputs for the micro model and inputs of the wrong width, all in one session folder."""
    import torch
    from sae_lens import StandardTrainingSAE, StandardTrainingSAEConfig
    from safetensors.numpy import load_file, save_file

    from interp.models import checkpoint_path
    from interp.models.tiny_vla import NormStats, TinyVLA
    from interp.models.tokenizer import load_tokenizer
    from interp.token_space import ClusterNeuron, NeuronCluster, save_cluster
    from steering.vectors import ConceptVectors, MethodVectors, save_vectors

    root = tmp_path_factory.mktemp("bad_inputs")
    tokenizer = load_tokenizer(checkpoint_path())
    rng = np.random.default_rng(0)
    stats = NormStats.from_arrays(rng.uniform(-0.8, 0.8, (200, 7)), rng.normal(0, 0.1, (200, 9)))
    stats = stats.with_scene(["bowl.x", "bowl.y", "drawer"], rng.normal(0, 0.05, (200, 3)))
    with _sae.one_thread(), torch.random.fork_rng():
        torch.manual_seed(0)
        model = TinyVLA(_models.small_config(len(tokenizer)), tokenizer, stats).eval()
        model.save_pretrained(root / "micro")
        for width in (D_MODEL, WRONG):
            torch.manual_seed(0)
            StandardTrainingSAE(
                StandardTrainingSAEConfig(d_in=width, d_sae=64, l1_coefficient=1.0)
            ).save_inference_model(root / f"sae{width}")
    for width in (D_MODEL, WRONG):
        direction = np.random.default_rng(width).normal(size=width).astype(np.float32)
        save_vectors(
            ConceptVectors("open", 1, {"residual": MethodVectors(direction, "residual")}),
            root / f"vec{width}.safetensors",
        )
    neurons = [ClusterNeuron(layer * D_FFN + n, layer, n, 0.5) for layer, n in ((0, 3), (1, 7))]
    save_cluster(NeuronCluster("fast", "knn", neurons, {"n_layers": N_LAYERS, "d_ffn": D_FFN}), root / "fast.yaml")
    other = [ClusterNeuron(layer * 512 + n, layer, n, 0.5) for layer, n in ((2, 3), (3, 7))]
    save_cluster(NeuronCluster("fast", "knn", other, {"n_layers": 4, "d_ffn": 512}), root / "other_model.yaml")
    broken = np.random.default_rng(1).normal(size=D_MODEL).astype(np.float32)
    broken[3] = np.nan
    save_vectors(
        ConceptVectors("open", 1, {"residual": MethodVectors(broken, "residual")}), root / "vec_nan.safetensors"
    )
    shutil.copytree(root / f"sae{D_MODEL}", root / "sae_inf")
    weights = load_file(root / "sae_inf" / "sae_weights.safetensors")
    weights["W_dec"][0, 0] = np.inf
    save_file(weights, root / "sae_inf" / "sae_weights.safetensors")
    clusters = (root / "fast.yaml").read_text()
    (root / "dup_clusters.yaml").write_text(clusters + clusters.splitlines()[0] + "\n")
    _sae.write_store(root / f"store{WRONG}.h5", rng.normal(size=(64, WRONG)).astype(np.float32))
    (root / "manifest.json").write_text(json.dumps({"a": "open_drawer", "b": "stove_on", "segments": []}))
    (root / "notes.txt").write_text("segments: not JSON\n")
    (root / "blob.bin").write_bytes(bytes(range(256)) * 4)
    (root / "demos.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n")  # an existing file, not a directory
    _sae.demo_file(root / "episodes.hdf5", ["open the drawer"], steps=2)  # demos that open: the error is elsewhere
    (root / "corpus.txt").write_text("open the drawer\nturn on the stove\n")
    return {p.stem if p.suffix else p.name: p for p in root.iterdir()}


def spec_text(fx: dict[str, Path], conditions: str, **top: object) -> str:
    """A spec on the micro model; ``top`` overrides top-level keys (written as YAML flow values)."""
    keys = {
        "model": str(fx["micro"]),
        "tasks": "[stove_on]",
        "episodes": 1,
        "max_steps": 2,
        "gifs": 0,
        "image_size": 32,
        **top,
    }
    return "".join(f"{k}: {v}\n" for k, v in keys.items()) + f"conditions:\n{conditions}"


def files_under(root: Path) -> set[Path]:
    return set(root.rglob("*"))


# ----- the table ---------------------------------------------------------------------------------
# Each row: (id, what to set up -> (argv, spec text or None), the message fragment).
# "SPEC" in argv is replaced by a spec file written from the text; "WORK" by the per-test folder.
def _ray_auto(monkeypatch) -> None:
    ray = pytest.importorskip("ray", reason="the [ray] extra")

    def no_cluster(*args, **kwargs):  # what ray.init(address="auto") raises with no cluster running
        raise ConnectionError(
            "Could not find any running Ray instance. Please specify the one to connect to "
            "by setting `--address` flag or `RAY_ADDRESS` environment variable."
        )

    monkeypatch.setattr(ray, "init", no_cluster)
    monkeypatch.setattr(ray, "is_initialized", lambda: False)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


UNSTEERED = "  - {name: unsteered, type: unsteered}\n"
RUN = ["experiment", "run", "SPEC", "--out", "WORK/run", "--quiet"]


def _evaluate(fx, *more: str) -> list[str]:
    """``evaluate`` on the micro model for one short episode into WORK/r, with ``more`` options."""
    return ["evaluate", "--model", str(fx["micro"]), "--task", "stove_on", "--episodes", "1", "--max-steps", "2",
            "--out", "WORK/r", "--quiet", *more]  # fmt: skip


def _steer_spec(fx, alpha: str = "2", extra: str = "") -> str:
    return f"type: vector\nvectors: {fx['vec32']}\nlayer: 1\nalpha: {alpha}\n{extra}"


CASES = [
    # --- experiment specs: types -----------------------------------------------------------------
    (
        "episodes-not-int",
        lambda fx: (RUN, spec_text(fx, UNSTEERED, episodes="two")),
        "key 'episodes' is 'two'; expected a whole number >= 1",
    ),
    (
        "seed-negative",
        lambda fx: (RUN, spec_text(fx, UNSTEERED, seed=-5)),
        "key 'seed' is -5; expected a whole number >= 0",
    ),
    (
        "conditions-string",
        lambda fx: (RUN, spec_text(fx, "").replace("conditions:\n", "conditions: unsteered\n")),
        "key 'conditions' is 'unsteered'; expected a non-empty list",
    ),
    (
        "base-dir-not-a-string",
        lambda fx: (RUN, spec_text(fx, UNSTEERED, base_dir=3)),
        "key 'base_dir' is 3; expected the folder the spec's relative paths resolve against",
    ),
    (
        "base-dir-missing",
        lambda fx: (RUN, spec_text(fx, UNSTEERED, base_dir="nowhere")),
        "spec.yaml: key 'base_dir' is 'nowhere': no folder at",
    ),
    (
        "styles-string",
        lambda fx: (RUN, spec_text(fx, UNSTEERED, styles="quickly")),
        "key 'styles' is 'quickly'; expected a non-empty list",
    ),
    (
        "alpha-string",
        lambda fx: (RUN, spec_text(fx, f"  - {{name: fast, type: neurons, clusters: {fx['fast']}, alpha: fast}}\n")),
        "conditions[0] ('fast') key 'alpha' is 'fast'; expected a finite number",
    ),
    (
        "unknown-type",
        lambda fx: (RUN, spec_text(fx, "  - {name: x, type: neuron}\n")),
        "conditions[0] ('x'): unknown type 'neuron'",
    ),
    (
        "sae-feature-without-layer",
        lambda fx: (
            RUN,
            spec_text(fx, f"  - {{name: f, type: sae_feature, sae: {fx['sae32']}, feature: 1, alpha: 3}}\n"),
        ),
        "conditions[0] ('f'): missing key(s) 'layer'",
    ),
    (
        "yaml-syntax",
        lambda fx: (RUN, "model: random\ntasks: [stove_on\nconditions: []\n"),
        "spec.yaml, line 3, column 11: not valid YAML",
    ),
    (
        "binary-spec",
        lambda fx: (["experiment", "run", str(fx["blob"]), "--out", "WORK/run"], None),
        "blob.bin: a binary file",
    ),
    (
        "spec-not-found",
        lambda fx: (["experiment", "run", "WORK/nope.yaml", "--out", "WORK/run"], None),
        "experiment spec not found",
    ),
    # --- experiment specs: what they point at ----------------------------------------------------
    (
        "missing-clusters",
        lambda fx: (RUN, spec_text(fx, "  - {name: fast, type: neurons, clusters: missing.yaml, alpha: 6}\n")),
        "conditions[0] ('fast') key 'clusters': clusters file not found",
    ),
    (
        "clusters-of-another-model",
        lambda fx: (
            RUN,
            spec_text(fx, f"  - {{name: fast, type: neurons, clusters: {fx['other_model']}, alpha: 6}}\n"),
        ),
        "was made for a model with n_layers 4, d_ffn 512",
    ),
    (
        "vector-wrong-width",
        lambda fx: (RUN, spec_text(fx, f"  - {{name: v, type: vector, vectors: {fx['vec16']}, alpha: 2}}\n")),
        "method 'residual' is 16 wide; expected 32",
    ),
    (
        "vector-layer-out-of-range",
        lambda fx: (RUN, spec_text(fx, f"  - {{name: v, type: vector, vectors: {fx['vec32']}, alpha: 2, layer: 9}}\n")),
        "key 'layer' is 9; expected a block index 0..1",
    ),
    (
        "sae-wrong-width",
        lambda fx: (
            RUN,
            spec_text(fx, f"  - {{name: f, type: sae_feature, sae: {fx['sae16']}, feature: 1, alpha: 3, layer: 1}}\n"),
        ),
        "has d_in 16; expected 32",
    ),
    (
        "sae-feature-out-of-range",
        lambda fx: (
            RUN,
            spec_text(
                fx, f"  - {{name: f, type: sae_feature, sae: {fx['sae32']}, feature: 999, alpha: 3, layer: 1}}\n"
            ),
        ),
        "key 'feature' is 999; expected 0..63",
    ),
    (
        "neurons-on-random-model",
        lambda fx: (
            RUN,
            spec_text(fx, f"  - {{name: fast, type: neurons, clusters: {fx['fast']}, alpha: 6}}\n", model="random"),
        ),
        "but key 'model' is 'random'; expected a model directory",
    ),
    (
        "missing-model",
        lambda fx: (RUN, spec_text(fx, UNSTEERED, model="no_such_model")),
        "key 'model' is 'no_such_model': no model directory at",
    ),
    (
        "missing-model-steered",
        lambda fx: (
            RUN,
            spec_text(fx, f"  - {{name: v, type: vector, vectors: {fx['vec32']}, alpha: 2}}\n", model="no_such_model"),
        ),
        "key 'model': model directory not found",
    ),
    # --- numbers that are not finite, wherever a number is read --------------------------------------
    (
        "spec-alpha-nan",
        lambda fx: (RUN, spec_text(fx, f"  - {{name: v, type: vector, vectors: {fx['vec32']}, alpha: .nan}}\n")),
        "conditions[0] ('v') key 'alpha' is nan; expected a finite number",
    ),
    (
        "spec-alpha-inf-in-a-list",
        lambda fx: (RUN, spec_text(fx, f"  - {{name: v, type: vector, vectors: {fx['vec32']}, alpha: [1, .inf]}}\n")),
        "key 'alpha' is [1, inf]; expected a finite number",
    ),
    (
        "steer-spec-alpha-nan",
        lambda fx: (_evaluate(fx, "--steer", "SPEC"), _steer_spec(fx, ".nan")),
        "spec.yaml key 'alpha' is nan; expected a finite number",
    ),
    (
        "steer-spec-alpha-minus-inf",
        lambda fx: (_evaluate(fx, "--steer", "SPEC"), _steer_spec(fx, "-.inf")),
        "spec.yaml key 'alpha' is -inf; expected a finite number",
    ),
    (
        "vectors-file-holds-nan",
        lambda fx: (RUN, spec_text(fx, f"  - {{name: v, type: vector, vectors: {fx['vec_nan']}, alpha: 2}}\n")),
        "vec_nan.safetensors: tensor 'residual/direction' holds 1 non-finite value(s)",
    ),
    (
        "sae-weights-hold-inf",
        lambda fx: (
            RUN,
            spec_text(
                fx, f"  - {{name: f, type: sae_feature, sae: {fx['sae_inf']}, feature: 1, alpha: 3, layer: 1}}\n"
            ),
        ),
        "sae_inf: tensor 'W_dec' holds 1 non-finite value(s)",
    ),
    (
        "cli-float-nan",
        lambda fx: (["collect", "--task", "stove_on", "--perturb", "nan", "--out", "WORK/x.hdf5", "--quiet"], None),
        "--perturb is nan; expected a finite number",
    ),
    (
        "cli-float-inf",
        lambda fx: (
            [
                "sae",
                "browse",
                "--sae",
                str(fx["sae32"]),
                "--model",
                str(fx["micro"]),
                "--demos",
                str(fx["demos"]),
                "--out",
                "WORK/site",
                "--alpha-scale",
                "inf",
                "--quiet",
            ],  # fmt: skip
            None,
        ),
        "--alpha-scale is inf; expected a finite number",
    ),
    (
        "cli-comma-separated-nan",
        lambda fx: (
            [
                "sae",
                "sweep",
                "--sae",
                str(fx["sae16"]),
                "--acts",
                str(fx["store16"]),
                "--out",
                "WORK/sweep",
                "--lrs",
                "1e-4,nan",
                "--quiet",
            ],  # fmt: skip
            None,
        ),
        "--lrs is '1e-4,nan'; expected comma-separated finite numbers",
    ),
    # --- a key given twice in any YAML -------------------------------------------------------------
    (
        "spec-duplicate-key",
        lambda fx: (RUN, spec_text(fx, UNSTEERED) + "episodes: 3\n"),
        "spec.yaml, line 9, column 1: not valid YAML (found duplicate key 'episodes' (first given on line 3))",
    ),
    (
        "spec-duplicate-key-in-a-condition",
        lambda fx: (RUN, spec_text(fx, "  - {name: u, type: unsteered, name: v}\n")),
        "spec.yaml, line 8, column 32: not valid YAML (found duplicate key 'name' (first given on line 8))",
    ),
    (
        "steer-spec-duplicate-key",
        lambda fx: (_evaluate(fx, "--steer", "SPEC"), _steer_spec(fx, "2", "alpha: 4\n")),
        "spec.yaml, line 5, column 1: not valid YAML (found duplicate key 'alpha' (first given on line 4))",
    ),
    (
        "clusters-duplicate-key",
        lambda fx: (
            RUN,
            spec_text(fx, f"  - {{name: fast, type: neurons, clusters: {fx['dup_clusters']}, alpha: 6}}\n"),
        ),
        "dup_clusters.yaml, line",
    ),
    # --- evaluate's inputs, all checked before its run folder exists -------------------------------
    (
        "evaluate-unknown-env",
        lambda fx: (_evaluate(fx, "--env", "mars"), None),
        "unknown env 'mars'",
    ),
    (
        "evaluate-unknown-task",
        lambda fx: (["evaluate", "--model", "random", "--task", "stove_of", "--out", "WORK/r"], None),
        "unknown task 'stove_of'",
    ),
    (
        "evaluate-unknown-style",
        lambda fx: (
            ["evaluate", "--model", "random", "--task", "stove_on", "--style", "fast", "--out", "WORK/r"],
            None,
        ),
        "unknown style 'fast'",
    ),
    # --- one-line errors of other commands --------------------------------------------------------
    (
        "vectors-sae-wrong-width",
        lambda fx: (
            [
                "vectors",
                "--model",
                str(fx["micro"]),
                "--manifest",
                str(fx["manifest"]),
                "--concept",
                "open",
                "--layer",
                "1",
                "--sae",
                str(fx["sae16"]),
                "--out",
                "WORK/v.safetensors",
                "--quiet",
            ],
            None,
        ),
        "the SAE has d_in 16; expected 32",
    ),
    (
        "vectors-manifest-not-json",
        lambda fx: (
            [
                "vectors",
                "--model",
                str(fx["micro"]),
                "--manifest",
                str(fx["notes"]),
                "--concept",
                "open",
                "--layer",
                "1",
                "--out",
                "WORK/v.safetensors",
            ],
            None,
        ),
        "notes.txt: not valid JSON",
    ),
    (
        "vectors-manifest-binary",
        lambda fx: (
            [
                "vectors",
                "--model",
                str(fx["micro"]),
                "--manifest",
                str(fx["blob"]),
                "--concept",
                "open",
                "--layer",
                "1",
                "--out",
                "WORK/v.safetensors",
            ],
            None,
        ),
        "blob.bin: a binary file",
    ),
    (
        "sae-eval-model-wrong-width",
        lambda fx: (
            [
                "sae",
                "eval",
                "--sae",
                str(fx["sae16"]),
                "--acts",
                str(fx["store16"]),
                "--model",
                str(fx["micro"]),
                "--demos",
                str(fx["episodes"]),
                "--out",
                "WORK/eval.json",
            ],
            None,
        ),
        "its residual stream is 32 wide but the SAE",
    ),
    (
        "train-policy-demos-file",
        lambda fx: (
            ["train-policy", "--demos", str(fx["demos"]), "--out", "WORK/policy", "--preset", "micro", "--quiet"],
            None,
        ),
        "demos.hdf5: cannot open as HDF5",
    ),
    (
        "activations-text-on-a-vla",
        lambda fx: (
            [
                "activations",
                "--model",
                str(fx["micro"]),
                "--out",
                "WORK/acts.h5",
                "--layer",
                "1",
                "--text",
                str(fx["corpus"]),
                "--quiet",
            ],
            None,
        ),
        "needs an observation",
    ),
    (
        "prompt-test-layer-out-of-range",
        lambda fx: (["prompt-test", "--model", str(fx["micro"]), "--out", "WORK/pt", "--layer", "5", "--quiet"], None),
        "inject layer 5: the model has layers 0..1",
    ),
    (
        "prompt-test-unknown-positions",
        lambda fx: (["prompt-test", "--out", "WORK/pt", "--positions", "action"], None),
        "inject positions 'action': expected one of instruction, image, state",
    ),
    (
        "ray-address-auto-no-cluster",
        lambda fx: (RUN + ["--executor", "ray", "--address", "auto"], spec_text(fx, UNSTEERED, model="random")),
        "--address auto: no Ray cluster to connect to",
    ),
    (
        "ray-address-nothing-listening",
        lambda fx: (
            RUN + ["--executor", "ray", "--address", f"127.0.0.1:{_free_port()}"],
            spec_text(fx, UNSTEERED, model="random"),
        ),
        "no Ray cluster answers at 127.0.0.1:",
    ),
]


@pytest.mark.parametrize("build, fragment", [pytest.param(b, f, id=i) for i, b, f in CASES])
def test_bad_input_is_one_line_exit_2_and_leaves_nothing(build, fragment, fx, tmp_path, cli, monkeypatch):
    argv, spec = build(fx)
    if spec is not None:
        (tmp_path / "spec.yaml").write_text(spec)
    if "--executor" in argv and "auto" in argv:
        _ray_auto(monkeypatch)
    argv = [str(tmp_path / "spec.yaml") if a == "SPEC" else a.replace("WORK", str(tmp_path)) for a in argv]
    before = files_under(tmp_path)
    code, out, err = cli(*argv)
    assert code == 2, (code, out, err)
    assert "Traceback" not in out + err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and fragment in errors[0], err
    assert "<unicode string>" not in err
    assert files_under(tmp_path) == before, f"left behind: {sorted(files_under(tmp_path) - before)}"


# ----- the spec validation on its own ------------------------------------------------------------
def test_a_valid_spec_with_every_condition_kind_passes_validation(fx, tmp_path):
    from steering.experiment.validation import load_spec, validate_spec

    path = tmp_path / "spec.yaml"
    path.write_text(
        spec_text(
            fx,
            UNSTEERED
            + "".join(
                [
                    f"  - {{name: fast, type: neurons, clusters: {fx['fast']}, alpha: [2, 6], sizes: [1, 2]}}\n",
                    "  - {name: random_fast, type: random_neurons, matched_to: fast, seed: 3}\n",
                    f"  - {{name: open, type: vector, vectors: {fx['vec32']}, alpha: 2, positions: instruction}}\n",
                    f"  - {{name: feature, type: sae_feature, sae: {fx['sae32']}, feature: 5, alpha: [1, 4], layer: 1, "
                    "phase: prefill}\n",
                ]
            ),
            styles="['', quickly]",
        )
    )
    spec = load_spec(path)
    validate_spec(spec)
    assert len(spec.grid()) == 1 + 4 + 4 + 1 + 2


def test_validation_runs_before_the_run_folder_exists(fx, tmp_path):
    from steering.experiment.run import run_experiment
    from steering.experiment.spec import SpecError
    from steering.experiment.validation import load_spec

    path = tmp_path / "spec.yaml"
    path.write_text(spec_text(fx, f"  - {{name: v, type: vector, vectors: {fx['vec16']}, alpha: 2}}\n"))
    with pytest.raises(SpecError, match=r"spec\.yaml: conditions\[0\] \('v'\) key 'vectors'"):
        run_experiment(load_spec(path), tmp_path / "run", quiet=True)
    assert not (tmp_path / "run").exists()


def test_a_run_whose_every_episode_crashed_exits_non_zero(fx, tmp_path, cli, monkeypatch):
    import steering.experiment.run as E
    from vla_steer.errors import VlaSteerError

    def cannot_apply(policy, point, spec):
        raise VlaSteerError("this intervention cannot be applied here")

    monkeypatch.setattr(E, "condition_context", cannot_apply)
    path = tmp_path / "spec.yaml"
    path.write_text(spec_text(fx, f"  - {{name: fast, type: neurons, clusters: {fx['fast']}, alpha: 6}}\n"))
    code, out, err = cli("experiment", "run", path, "--out", tmp_path / "run", "--quiet")
    assert code == 1 and "Traceback" not in err  # the input was fine: the run failed (not 2)
    assert len([line for line in err.splitlines() if line.startswith("error:")]) == 1
    assert "every episode of" in err and "this intervention cannot be applied here" in err
    assert (tmp_path / "run" / "summary.json").is_file()  # what was run is kept, and says it crashed


# ----- outputs: checked before any work; --overwrite never deletes an input -----------------------
def digests(root: Path) -> dict[Path, str]:
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def one_error(err: str) -> str:
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, err
    return errors[0]


@pytest.mark.parametrize("command", ["evaluate", "collect"])
def test_a_negative_seed_is_refused_before_anything_is_written(command, tmp_path, cli):
    out = tmp_path / ("r" if command == "evaluate" else "x.hdf5")
    model = ["--model", "random"] if command == "evaluate" else []
    code, _, err = cli(command, *model, "--task", "stove_on", "--episodes", "1", "--seed", "-5", "--out", out)
    assert code == 2 and "--seed" in err and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []


def test_collect_onto_an_existing_file_needs_overwrite(tmp_path, cli):
    out = tmp_path / "x.hdf5"
    collect = ["collect", "--episodes", "1", "--image-size", "16", "--out", out, "--quiet"]
    assert cli(*collect, "--task", "stove_on").code == 0
    kept = digests(tmp_path)
    code, _, err = cli(*collect, "--task", "open_drawer")
    assert code == 2
    line = one_error(err)
    assert str(out) in line and "--overwrite" in line, line
    assert digests(tmp_path) == kept  # the other task's demonstrations are untouched
    assert cli(*collect, "--task", "open_drawer", "--overwrite").code == 0
    import h5py

    with h5py.File(out, "r") as f:
        assert json.loads(f["data"].attrs["problem_info"])["problem_name"] == "open_drawer"


def test_evaluate_refuses_an_unknown_env_before_its_run_folder_exists(tmp_path, cli):
    run = ["evaluate", "--model", "random", "--task", "stove_on", "--episodes", "1", "--max-steps", "2"]
    code, _, err = cli(*run, "--env", "mars", "--out", tmp_path / "r", "--quiet")
    assert code == 2 and "unknown env 'mars'" in one_error(err)
    assert not (tmp_path / "r").exists()
    code, _, err = cli(*run, "--out", tmp_path / "r", "--quiet")  # the right command, same folder, no --overwrite
    assert code == 0, err
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["episodes"] == 1


@pytest.mark.parametrize("relative", [False, True], ids=["absolute", "cwd"])
def test_overwrite_refuses_an_out_that_holds_the_inputs(relative, fx, tmp_path, cli, monkeypatch):
    work = tmp_path / "D"
    shutil.copytree(fx["sae32"], work / "sae")
    shutil.copy(fx["demos"], work / "demos.hdf5")
    kept = digests(work)
    if relative:
        monkeypatch.chdir(work)
        paths = ["sae", "demos.hdf5", "."]
    else:
        paths = [work / "sae", work / "demos.hdf5", work]
    sae, demos, out = paths
    browse = ["sae", "browse", "--sae", sae, "--model", fx["micro"], "--demos", demos, "--quiet"]
    for target in (out, Path(out) / "..", sae):  # the folder holding the inputs, its parent, an input itself
        code, _, err = cli(*browse, "--out", target, "--overwrite")
        assert code == 2
        refusal = one_error(err)  # the folder holding the inputs, or the working directory itself
        assert "an input of this command; choose another --out" in refusal or "the working directory" in refusal
        assert digests(work) == kept


# ----- artifacts used where they were not made: refused, unless --allow-mismatch (recorded) --------
FOREIGN_DIGEST = "ab" * 32


@pytest.fixture(scope="session")
def foreign(fx, tmp_path_factory) -> dict[str, Path]:
    """Artifacts that fit the micro model's widths but record another origin: an SAE trained at layer
    0, a store of its width captured at layer 1, a steering spec and a vectors file of another model."""
    import yaml

    from steering.vectors import ConceptVectors, MethodVectors, save_vectors

    root = tmp_path_factory.mktemp("foreign")
    shutil.copytree(fx[f"sae{D_MODEL}"], root / "sae_l0")
    cfg = json.loads((root / "sae_l0" / "cfg.json").read_text())
    cfg["metadata"] = {**(cfg.get("metadata") or {}), "hook_layer": 0, "positions": "instruction"}
    (root / "sae_l0" / "cfg.json").write_text(json.dumps(cfg))
    _sae.write_store(root / "store_l1.h5", np.random.default_rng(2).normal(size=(64, D_MODEL)).astype(np.float32))
    steer = {"type": "vector", "vectors": str(fx["vec32"]), "layer": 1, "alpha": 2.0}
    (root / "preset.yaml").write_text(yaml.safe_dump({**steer, "model": "other", "weights_sha256": FOREIGN_DIGEST}))
    direction = np.random.default_rng(3).normal(size=D_MODEL).astype(np.float32)
    save_vectors(
        ConceptVectors(
            "open",
            1,
            {"residual": MethodVectors(direction, "residual")},
            {"model": "other", "weights_sha256": FOREIGN_DIGEST},
        ),
        root / "vec_other.safetensors",
    )
    return {p.stem if p.suffix else p.name: p for p in root.iterdir()}


def _mismatch_cases(fx, foreign, work: Path) -> dict[str, tuple[list, str]]:
    """name -> (argv without --allow-mismatch, the message fragment)."""
    sae_at_1 = f"  - {{name: f, type: sae_feature, sae: {foreign['sae_l0']}, feature: 1, alpha: 3, layer: 1}}\n"
    preset = f"  - {{name: s, type: spec, file: {foreign['preset']}}}\n"
    (work / "sae_spec.yaml").write_text(spec_text(fx, sae_at_1))
    (work / "preset_spec.yaml").write_text(spec_text(fx, preset))
    sae_on_state = sae_at_1.replace("layer: 1", "layer: 0, positions: state")
    (work / "sae_positions_spec.yaml").write_text(spec_text(fx, sae_on_state))
    run = ["--out", work / "run", "--quiet"]
    return {
        "experiment-sae-at-another-layer": (
            ["experiment", "run", work / "sae_spec.yaml", *run],
            "records hook_layer 0 (the layer it was trained at), but key 'layer' is 1",
        ),
        "experiment-sae-on-other-positions": (
            ["experiment", "run", work / "sae_positions_spec.yaml", *run],
            "records positions 'instruction' (the tokens it was trained on), but key 'positions' is 'state'",
        ),
        "sae-eval-store-of-another-layer": (
            ["sae", "eval", "--sae", foreign["sae_l0"], "--acts", foreign["store_l1"], "--out", work / "eval.json"],
            "was captured at layer 1",
        ),
        "experiment-preset-of-another-model": (
            ["experiment", "run", work / "preset_spec.yaml", *run],
            "key 'file': " + str(foreign["preset"].resolve()) + " records model 'other'",
        ),
        "evaluate-preset-of-another-model": (
            [a.replace("WORK", str(work)) for a in _evaluate(fx, "--steer", str(foreign["preset"]))],
            "records model 'other'",
        ),
        "steer-spec-vectors-of-another-model": (
            [
                "steer-spec",
                "--vectors",
                foreign["vec_other"],
                "--model",
                fx["micro"],
                "--alpha",
                "2",
                "--out",
                work / "s.yaml",
            ],  # fmt: skip
            f"--vectors {foreign['vec_other']} records model 'other' (weights_sha256 {FOREIGN_DIGEST[:12]}...)",
        ),
    }


MISMATCHES = [
    "experiment-sae-at-another-layer",
    "experiment-sae-on-other-positions",
    "sae-eval-store-of-another-layer",
    "experiment-preset-of-another-model",
    "evaluate-preset-of-another-model",
    "steer-spec-vectors-of-another-model",
]


@pytest.mark.parametrize("name", MISMATCHES)
def test_an_artifact_used_where_it_was_not_made_is_refused(name, fx, foreign, tmp_path, cli):
    argv, fragment = _mismatch_cases(fx, foreign, tmp_path)[name]
    inputs = {**digests(foreign["sae_l0"].parent), **digests(fx["micro"].parent)}
    before = files_under(tmp_path)
    code, out, err = cli(*argv)
    assert code == 2, (code, out, err)
    line = one_error(err)
    assert fragment in line and "pass --allow-mismatch to use it anyway" in line, line
    assert files_under(tmp_path) == before, f"left behind: {sorted(files_under(tmp_path) - before)}"
    assert {**digests(foreign["sae_l0"].parent), **digests(fx["micro"].parent)} == inputs


@pytest.mark.parametrize("name", MISMATCHES)
def test_allow_mismatch_uses_it_and_the_output_records_it(name, fx, foreign, tmp_path, cli):
    argv, _ = _mismatch_cases(fx, foreign, tmp_path)[name]
    with pytest.warns(UserWarning, match="used anyway: --allow-mismatch"):
        code, out, err = cli(*argv, "--allow-mismatch")
    assert code == 0, (code, out, err)
    assert "Traceback" not in err
    if name.startswith("experiment"):
        assert json.loads((tmp_path / "run" / "config.json").read_text())["allow_mismatch"] is True
    elif name.startswith("evaluate"):
        config = json.loads((tmp_path / "r" / "config.json").read_text())
        assert '"allow_mismatch": true' in json.dumps(config)
    elif name.startswith("sae-eval"):
        assert json.loads((tmp_path / "eval.json").read_text())["allow_mismatch"] is True
    else:
        import yaml

        written = yaml.safe_load((tmp_path / "s.yaml").read_text())
        assert "--allow-mismatch" in written["description"]


# ----- a run with fewer episodes than it promises ----------------------------------------------------
def test_report_on_an_incomplete_run_says_so_and_exits_1(tmp_path, cli):
    spec = tmp_path / "spec.yaml"
    spec.write_text("model: random\ntasks: [stove_on]\nepisodes: 2\nmax_steps: 2\ngifs: 0\nimage_size: 32\n"
                    "conditions:\n" + UNSTEERED)  # fmt: skip
    assert cli("experiment", "run", spec, "--out", tmp_path / "run", "--quiet").code == 0
    complete = cli("report", tmp_path / "run")
    assert complete.code == 0 and "warning:" not in complete.err, complete
    assert "Incomplete run" not in (tmp_path / "run" / "report.html").read_text()
    log = tmp_path / "run" / "episodes.jsonl"
    log.write_text(log.read_text().splitlines(keepends=True)[0])  # the first of the 2 episodes
    kept = digests(tmp_path / "run")
    kept.pop(tmp_path / "run" / "report.html")
    code, out, err = cli("report", tmp_path / "run")
    assert code == 1, (code, out, err)
    assert "Traceback" not in err
    warnings_ = [line for line in err.splitlines() if line.startswith("warning:")]
    assert len(warnings_) == 1 and "is incomplete: 1 of 2 episodes" in warnings_[0], err
    assert "Incomplete run" in (tmp_path / "run" / "report.html").read_text()
    after = digests(tmp_path / "run")
    after.pop(tmp_path / "run" / "report.html")
    assert after == kept
    assert cli("report", tmp_path / "run", "--markdown").code == 1


# ----- base_dir applies to spec files too --------------------------------------------------------------
def test_base_dir_resolves_spec_condition_files(fx, tmp_path):
    from steering.experiment.validation import load_spec

    (tmp_path / "specs").mkdir()
    (tmp_path / "assets").mkdir()
    (tmp_path / "assets" / "open.yaml").write_text(_steer_spec(fx))
    spec = tmp_path / "specs" / "spec.yaml"
    spec.write_text(spec_text(fx, "  - {name: s, type: spec, file: open.yaml}\n", base_dir="../assets"))
    (condition,) = load_spec(spec).conditions
    assert condition["vectors"] == str(fx["vec32"]) and condition["name"] == "s"
