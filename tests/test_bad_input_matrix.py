"""A generated bad-input matrix over the whole command line, read off the CLI parser itself (a new
command or option is covered without an edit here).

Every path parameter x {missing, directory, existing file, empty, truncated, random bytes,
unwritable} and every numeric option x {nan, inf, negative, zero}. A case a command must refuse runs
in this process through ``steering.cli.main``: exit 2, one ``error:`` line, no traceback, and every
input file's hash unchanged. A case that is legitimate is named in :data:`ACCEPTED` with why, and
asserted accepted by the same checks the command runs first (the parser, or the path checks of
steering/cli/outputs.py), without running the command's work.

The other required parameters get valid values (one small valid file of each input kind), so each
case fails on the value it varies, before any model loads.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import json
import os
import shutil
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import typer

from interp.value_vectors import META_FILE, TOP_TOKENS_FILE
from steering.cli import app
from steering.cli import outputs as OUT
from steering.cli.running import run

TESTS = Path(__file__).resolve().parent
SHIPPED_SAE = TESTS.parent / "interp" / "models" / "checkpoints" / "tiny-vla-default-saes" / "l2-instruction-topk32"
PATH_CASES = ("missing", "directory", "existing file", "empty", "truncated", "random bytes", "unwritable")
NUMBER_CASES = {"nan": "nan", "inf": "inf", "negative": "-1", "zero": "0"}

#: (option, case) a command legitimately takes; each with why. "*" stands for any command.
ACCEPTED: dict[tuple[str, str], str] = {
    ("--out", "missing"): "an output that does not exist yet is the usual case",
    ("--seed", "zero"): "seed 0 is a seed",
    ("--buffer", "zero"): "no padding around a band",
    ("--bootstrap", "zero"): "no bootstrap resamples: point estimates only",
    ("--gifs", "zero"): "no GIFs",
    ("--checkpoint-every", "zero"): "no checkpoints",
    ("--dim", "zero"): "state column 0",
    ("--layer", "zero"): "layer 0",
    ("--alpha", "zero"): "alpha 0: the unsteered control",
    ("--alpha", "negative"): "a negative alpha steers the other way",
    ("--goal", "zero"): "a goal of no change",
    ("--goal", "negative"): "a goal of a decrease",
    ("--min-displacement", "zero"): "any displacement separates",
    ("--band", "zero"): "a band from the very start",
    ("--l1", "zero"): "no L1 penalty (top-k SAEs need none)",
    ("--min-success", "zero"): "keep any alpha",
    ("--expert-version", "zero"): "refused by the command before any work (an unknown version)",
    ("--expert-version", "negative"): "refused by the command before any work (an unknown version)",
    ("--layer", "negative"): "refused by the command before any work where the model has no such layer",
    ("--dim", "negative"): "refused by the command before any work (no such state column)",
    ("--text", "existing file"): "any text file is a corpus",
    ("--text", "truncated"): "half a corpus is a corpus",
    ("--perturb", "zero"): "no perturbed episodes",
}
#: Valid values of the required parameters that name no file, by parameter name.
REQUIRED = {
    "alpha": "1",
    "concept": "open",
    "layer": "1",
    "pairs": "open:front",
    "more_pairs": None,
    "model": "tiny-vla-default",
}


def _load(name: str, path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ----- the parser, read --------------------------------------------------------------------------
@functools.cache
def _cli():
    """The click group `vla-steer` runs, built once (typer builds it anew on every call of ``main``,
    which would cost more than most cases here)."""
    return typer.main.get_command(app)


def _commands(group=None, prefix=()):
    group = group or _cli()
    for name, command in sorted(group.commands.items()):
        if hasattr(command, "commands"):
            yield from _commands(command, (*prefix, name))
        else:
            yield (*prefix, name), command


def _annotation(param) -> str:
    return str(getattr(param.type_descriptor, "annotation", ""))


def _is_path(param) -> bool:
    return "Path" in _annotation(param) or param.name in ("model", "sae")


def _numeric(param) -> bool:
    text = _annotation(param)
    return ("int" in text or "float" in text) and not getattr(param, "is_flag", False) and not param.hidden


def _flag(param) -> str:
    return param.opts[0] if param.opts[0].startswith("-") else param.name.upper()


def _argv(path, command, values: dict[str, str]) -> list[str]:
    """The command line giving ``values`` (parameter name -> text; arguments in their order)."""
    argv, positional = [*path], []
    for param in command.params:
        if param.name not in values or values[param.name] is None:
            continue
        if param.opts[0].startswith("-"):
            argv += [param.opts[0], values[param.name]]
            if "tuple" in _annotation(param):
                argv.append(values[param.name])
        else:
            positional.append(values[param.name])
    return argv + positional


# ----- valid inputs of every kind ----------------------------------------------------------------
@pytest.fixture(scope="module")
def valid(tmp_path_factory) -> dict[str, Path]:
    from steering.vectors import ConceptVectors, MethodVectors, save_vectors

    sae_conftest = _load("_matrix_sae_conftest", TESTS / "sae" / "conftest.py")
    root = tmp_path_factory.mktemp("matrix_inputs")
    sae_conftest.demo_file(root / "demos.hdf5", ["open the drawer", "close the drawer"], steps=2, size=16)
    shutil.copytree(SHIPPED_SAE, root / "sae")
    sae_conftest.write_store(root / "acts.h5", np.random.default_rng(0).normal(size=(32, 128)).astype(np.float32))
    direction = np.random.default_rng(1).normal(size=128).astype(np.float32)
    save_vectors(
        ConceptVectors("open", 2, {"residual": MethodVectors(direction, "residual")}), root / "vec.safetensors"
    )
    (root / "manifest.json").write_text(json.dumps({"a": "open", "b": "close", "segments": []}))
    (root / "spec.yaml").write_text(
        "model: tiny-vla-default\ntasks: [stove_on]\nepisodes: 1\nmax_steps: 2\n"
        "conditions:\n  - {name: unsteered, type: unsteered}\n"
    )
    (root / "steer.yaml").write_text(f"type: vector\nvectors: {root / 'vec.safetensors'}\nlayer: 2\nalpha: 1\n")
    (root / "clusters.yaml").write_text(
        "name: fast\nmethod: knn\nneurons:\n  - {flat_index: 3, layer: 0, neuron: 3, cosine: 0.5}\n"
        "model: {n_layers: 4, d_ffn: 512}\n"
    )
    (root / "corpus.txt").write_text("open the drawer\nturn on the stove\n")
    (root / "run").mkdir()
    (root / "run" / "config.json").write_text(json.dumps({"kind": "experiment"}))
    (root / "run" / "episodes.jsonl").write_text(json.dumps({"condition": "unsteered", "episode": 0}) + "\n")
    unsteered = {"params": {}, "displacement_per_step": 0.01, "success_rate": 1.0, "episodes": 1}
    (root / "run" / "summary.json").write_text(json.dumps({"conditions": {"unsteered": unsteered}}))
    (root / "top_tokens").mkdir()
    (root / "top_tokens" / META_FILE).write_text(json.dumps({"model": {"d_ffn": 512}, "final_norm": False}))
    row = {"layer": 0, "neuron": 3, "token_ids": [5, 7], "logits": [0.5, 0.25]}
    (root / "top_tokens" / TOP_TOKENS_FILE).write_text(json.dumps(row) + "\n")
    (root / "sweep").mkdir()
    (root / "sweep" / "points.json").write_text("{}")
    (root / "study").mkdir()
    shutil.copytree(root / "run", root / "study" / "comparison")
    (root / "functional").mkdir()  # a run `vla-steer functional` has read (its one episode, its result)
    shutil.copy(root / "run" / "episodes.jsonl", root / "functional")
    result = {"run": str(root / "functional"), "episodes": 1, "methods": ["residual"], "concepts": ["faster", "open"]}
    result |= {"concepts_by_method": {"residual": ["faster", "open"]}, "alphas": {"residual": [1.0]}}
    result |= {"correction": {"method": "holm", "tests": 4}, "cells": [], "normalised": [], "prediction": {}}
    (root / "functional" / "functional.json").write_text(json.dumps(result))
    return {p.stem: p for p in root.iterdir()}


#: Parameter name -> the valid input (a key of ``valid``) it takes; a path parameter missing here fails
#: test_every_path_parameter_has_a_valid_input (name what a new one reads).
KINDS = {
    "demos": "demos", "a": "demos", "b": "demos", "source": "demos", "acts": "acts", "eval_acts": "acts",
    "sae": "sae", "vectors": "vec", "vectors_file": "vec", "manifest": "manifest", "clusters": "clusters",
    "like": "clusters", "steer": "steer", "spec": "spec", "text": "corpus", "run": "run", "tuning": "run",
    "top_tokens": "top_tokens", "sweeps": "sweep", "studies": "study", "functional": "functional", "model": None,
    "base_lm": None,
}  # fmt: skip


def _valid_value(name: str, valid: dict[str, Path]) -> str:
    if name in ("model", "base_lm"):
        return "base-lm" if name == "base_lm" else "tiny-vla-default"
    return str(valid[KINDS[name]])


def _required_values(command, valid, work: Path, varied: str) -> dict[str, str]:
    """Valid values of the parameters the command needs besides ``varied``: the required ones, the
    model, and one of a group of which exactly one must be given (``one_of``; ``varied`` if in it)."""
    one_of = getattr(command, "one_of", ())
    chosen = varied if varied in one_of else next(iter(one_of), None)
    values = {}
    for param in command.params:
        if not (param.required or param.name in ("model", chosen)) or param.name == varied:
            continue
        if param.name == "out":
            values["out"] = str(work / "result")
        elif _is_path(param) and param.name in KINDS:
            values[param.name] = _valid_value(param.name, valid)
        else:
            values[param.name] = REQUIRED[param.name]
    return values


# ----- the cases ---------------------------------------------------------------------------------
def _path_cases():
    for path, command in _commands():
        for param in command.params:
            if _is_path(param):
                for case in PATH_CASES:
                    yield pytest.param(path, param.name, case, id=f"{' '.join(path)} {_flag(param)} {case}")


def _number_cases():
    for path, command in _commands():
        for param in command.params:
            if _numeric(param):
                for case in NUMBER_CASES:
                    yield pytest.param(path, param.name, case, id=f"{' '.join(path)} {_flag(param)} {case}")


@functools.cache
def _command(path):
    return dict(_commands())[tuple(path)]


def _param(command, name):
    return next(p for p in command.params if p.name == name)


def _bad_path(case: str, kind_of: str | None, valid: dict[str, Path], work: Path) -> Path:
    """The path of ``case`` for a parameter whose valid input is ``valid[kind_of]`` (None: a model)."""
    source = valid[kind_of] if kind_of else None
    target = work / ("bad" + (source.suffix if source is not None and source.is_file() else ""))
    if case == "missing":
        return work / "nowhere" / "missing.bin"
    if case == "directory":
        target.mkdir()
    elif case == "existing file":
        target = work / "notes.txt"
        target.write_text("segments: not what this option reads\n")
    elif case == "empty":
        target.write_bytes(b"")
    elif case in ("truncated", "random bytes"):
        source = source or Path(_model_dir())
        if source.is_dir():
            shutil.copytree(source, target)
            victim = max((p for p in target.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
        else:
            shutil.copy(source, target)
            victim = target
        data = victim.read_bytes()
        victim.write_bytes(data[: len(data) // 2] if case == "truncated" else os.urandom(max(len(data), 64)))
    elif case == "unwritable":
        return _unwritable(work)
    return target


def _model_dir() -> Path:
    from interp.models import checkpoint_path

    return checkpoint_path("tiny-vla-default")


def _unwritable(work: Path) -> Path:
    """A place nothing can be created: a read-only folder (a pseudo-filesystem as root, whom permission
    bits do not stop)."""
    if os.geteuid() == 0:
        return Path("/proc") / "vla-steer-matrix" / "out"
    locked = work / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    return locked / "out"


def digests(root: Path) -> dict[str, str]:
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def _refused(cli_argv: list[str], capsys) -> tuple[int, str]:
    capsys.readouterr()
    try:
        run(_cli(), cli_argv)  # what steering.cli.main runs, with the group built once
        code = 0
    except SystemExit as done:
        code = done.code if isinstance(done.code, int) else 1
    captured = capsys.readouterr()
    return code, captured.out + captured.err


def _assert_one_line_exit_2(code: int, text: str, named: str) -> None:
    assert code == 2, text
    assert "Traceback" not in text, text
    errors = [line for line in text.splitlines() if line.startswith("error:") or line.startswith("Error")]
    usage = "Usage:" in text  # a click usage error: its box names the option
    assert len(errors) == 1 or usage, text
    assert named in text, f"the message does not name {named!r}: {text}"


# ----- tests -------------------------------------------------------------------------------------
def test_every_path_parameter_has_a_valid_input():
    unknown = sorted(
        {f"{' '.join(p)} {_flag(x)}" for p, c in _commands() for x in c.params if _is_path(x) and x.name != "out"
         and x.name not in KINDS}
    )  # fmt: skip
    assert not unknown, f"path parameters with no valid input in KINDS: {unknown}"
    assert set(KINDS) - {"model", "base_lm"} <= set(OUT.INPUT_KINDS), "every kind here is checked by outputs.py"


@pytest.mark.parametrize(("path", "name", "case"), list(_path_cases()))
def test_a_bad_path_is_refused_in_one_line(path, name, case, valid, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    command = _command(path)
    param = _param(command, name)
    work = tmp_path / "work"
    work.mkdir()
    values = _required_values(command, valid, work, name)
    if name == "out":
        kind, may_be_input = getattr(param.type_descriptor.parameter_info, "output_kind", None) or (None, False)
        bad = _bad_path(case, "corpus", valid, work) if case != "missing" else work / "new" / "result"
        values["out"] = str(bad)
        chosen = kind(values) if callable(kind) else kind
        good = (
            case == "missing"
            or (case == "directory" and chosen != OUT.FILE)
            or (case in ("existing file", "empty", "truncated", "random bytes") and chosen != OUT.DIR)
        )
        if good:  # the output checks take it; the command then writes (or replaces) it
            OUT.check_output(bad, chosen, [], may_be_input)
            return
    else:
        if case == "unwritable" or ACCEPTED.get((_flag(param), case)):
            # reading needs no write permission (and root ignores permission bits): a valid input in a
            # read-only place is taken by the input checks
            OUT.check_input(name, Path(_valid_value(name, valid)))
            return
        bad = _bad_path(case, KINDS[name], valid, work)
        values[name] = str(bad)
    before = digests(Path(valid["demos"]).parent)
    code, text = _refused(_argv(path, command, values), capsys)
    _assert_one_line_exit_2(code, text, bad.name if case != "unwritable" else "--out")
    assert digests(Path(valid["demos"]).parent) == before


@pytest.mark.parametrize(("path", "name", "case"), list(_number_cases()))
def test_a_bad_number_is_refused_in_one_line(path, name, case, valid, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    command = _command(path)
    param = _param(command, name)
    values = _required_values(command, valid, tmp_path, name)
    values[name] = NUMBER_CASES[case]
    argv = _argv(path, command, values)
    from vla_steer.errors import VlaSteerError

    try:
        command.make_context(" ".join(path), argv[len(path) :])
        parsed = True
    except (typer.BadParameter, VlaSteerError, Exception) as err:  # click's usage errors and ours
        parsed = not (isinstance(err, VlaSteerError) or type(err).__name__ in ("BadParameter", "UsageError"))
    if parsed:
        reason = ACCEPTED.get((_flag(param), case))
        assert reason, f"{' '.join(argv)} is accepted; refuse it, or name it in ACCEPTED with why"
        return
    before = digests(Path(valid["demos"]).parent)
    code, text = _refused(argv, capsys)
    _assert_one_line_exit_2(code, text, _flag(param))
    assert digests(Path(valid["demos"]).parent) == before


def test_the_matrix_covers_every_command():
    commands = {" ".join(p) for p, _ in _commands()}
    covered = {" ".join(c.values[0]) for c in [*_path_cases(), *_number_cases()]}
    assert len(list(_path_cases())) + len(list(_number_cases())) > 300
    assert {"collect", "sae browse", "experiment run", "evaluate", "render-demo", "sae eval"} <= covered
    assert commands - covered <= {"tasks", "models"}, commands - covered
