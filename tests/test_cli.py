"""The CLI: instant help (no heavy imports at module level), tasks listing, the exit codes, one-line
errors and warnings, deprecated spellings that still work, the rule for a run's output folder, and
help texts that describe behaviour only."""

import ast
import re
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Annotated

import pytest
import typer

HEAVY = ("torch", "mujoco", "h5py", "sae_lens", "matplotlib", "transformers", "gymnasium", "sklearn")
PROJECT = ("vla_steer", "interp", "rollouts", "sae", "steering")
CLI_DIR = Path(__file__).resolve().parents[1] / "steering" / "cli"


def test_cli_module_imports_nothing_heavy():
    code = "import sys, steering.cli; print(','.join(m for m in %r if m in sys.modules))" % (HEAVY,)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"heavy modules imported by `vla-steer --help`: {out.stdout}"


def test_the_cli_modules_import_only_typer_and_the_standard_library_at_the_top():
    """Project modules (which pull in torch and mujoco) are imported inside the commands."""
    allowed = set(sys.stdlib_module_names) | {"typer", "__future__"}
    for path in sorted(CLI_DIR.glob("*.py")):
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""] if node.level == 0 else []
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                assert top in allowed or name == "steering.cli", f"{path.name}: imports {name} at the top"


def test_help_lists_the_commands():
    out = subprocess.run([sys.executable, "-m", "steering.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for command in ("tasks", "collect", "render-demo", "inspect", "sae", "experiment", "evaluate", "demo"):
        assert command in out.stdout


def test_tasks_lists_every_task_and_style():
    from rollouts.tasks import TASKS

    out = subprocess.run([sys.executable, "-m", "steering.cli", "tasks"], capture_output=True, text=True)
    assert out.returncode == 0
    for name, task in TASKS.items():
        assert name in out.stdout and task.instruction in out.stdout
    assert "quickly" in out.stdout and "high" in out.stdout


def test_missing_file_is_a_one_line_error_with_exit_code_2(tmp_path):
    missing = tmp_path / "nope.hdf5"
    out = subprocess.run(
        [sys.executable, "-m", "steering.cli", "render-demo", str(missing), "--out", str(tmp_path / "x.gif")],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2
    assert "nope.hdf5" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


# ----- exit codes, errors and warnings, on a small app run the way `vla-steer` runs ---------------------
TOY = """
import sys, warnings
import typer
from steering.cli import options as O
from steering.cli.running import RunFailed, run
from vla_steer.errors import VlaSteerError

app = typer.Typer(pretty_exceptions_enable=False)


@app.command()
def act(what: str, quiet: O.Quiet = False) -> None:
    if what == "bad-input":
        raise VlaSteerError("spec.yaml: key 'x' is 'y'\\n  expected a number")
    if what == "failed":
        raise RunFailed("every episode crashed")
    if what == "interrupted":
        raise KeyboardInterrupt
    if what == "warn":
        warnings.warn("the library says\\nso, from a long path", UserWarning)
    if what == "bar":
        from tqdm import tqdm

        for _ in tqdm(range(3), desc="library bar"):      # a library's bar: no disable= passed
            pass
    typer.echo("done")


run(app, sys.argv[1:])
"""


@pytest.mark.parametrize(
    "argv, code, err",
    [
        (["fine"], 0, []),
        (["bad-input"], 2, ["error: spec.yaml: key 'x' is 'y'; expected a number"]),
        (["failed"], 1, ["error: every episode crashed"]),
        (["interrupted"], 130, ["interrupted"]),
        (["warn"], 0, ["warning: the library says; so, from a long path"]),
        (["bar", "--quiet"], 0, []),
    ],
)
def test_exit_codes_and_one_line_messages(argv, code, err, tmp_path):
    (tmp_path / "toy.py").write_text(TOY)
    done = subprocess.run([sys.executable, str(tmp_path / "toy.py"), *argv], capture_output=True, text=True)
    assert done.returncode == code, done.stderr
    assert done.stderr.strip().splitlines() == err, done.stderr


def test_quiet_turns_off_every_progress_bar_then_puts_them_back(tmp_path):
    from tqdm import tqdm

    from steering.cli.running import hide_progress_bars

    init = vars(tqdm)["__init__"]
    restore = hide_progress_bars()
    try:
        assert (
            tqdm(range(3), desc="library bar").disable
            and tqdm(range(3), None, None, True, None, None, 0.1, 10.0, None, None, False).disable
        )
    finally:
        restore()
    assert vars(tqdm)["__init__"] is init and not tqdm(range(3), file=open(tmp_path / "bar", "w")).disable


# ----- deprecated spellings ---------------------------------------------------------------------------------
def test_the_model_as_first_argument_still_works_and_warns(tmp_path, cli):
    from steering.cli.options import DeprecatedSpelling

    missing = tmp_path / "no_model"
    with pytest.warns(DeprecatedSpelling, match="write `vla-steer value-vectors --model "):
        done = cli("value-vectors", missing, "--out", tmp_path / "vv")
    assert done.code == 2 and "model directory not found: " + str(missing) in done.err  # read as the model
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecatedSpelling)
        done = cli("value-vectors", "--model", missing, "--out", tmp_path / "vv")
    assert done.code == 2 and "model directory not found: " + str(missing) in done.err
    assert cli("value-vectors", "a", "--model", "b", "--out", tmp_path / "vv").code == 2  # given twice
    assert cli("value-vectors", "--out", tmp_path / "vv").code == 2  # not given


def test_a_deprecation_is_one_warning_line_on_the_command_line(tmp_path):
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "steering.cli",
            "value-vectors",
            str(tmp_path / "no_model"),
            "--out",
            str(tmp_path / "vv"),
        ],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr.splitlines()[0] == (
        f"warning: `vla-steer value-vectors MODEL` is deprecated: write "
        f"`vla-steer value-vectors --model {tmp_path / 'no_model'}`"
    )
    assert done.stderr.splitlines()[1].startswith("error: ")


# ----- the rule for a run's output folder -------------------------------------------------------------------
def test_a_run_that_cannot_resume_needs_overwrite_for_a_folder_that_holds_something(tmp_path, cli):
    out = tmp_path / "pt"
    out.mkdir()
    (out / "prompt_tests.json").write_text("{}")
    done = cli("prompt-test", "--out", out, "--episodes", "1", "--quiet")
    assert done.code == 2 and "cannot resume" in done.err and "--overwrite" in done.err
    assert (out / "prompt_tests.json").read_text() == "{}"


def test_overwrite_never_deletes_what_the_command_reads(tmp_path, cli):
    out = tmp_path / "sae"
    out.mkdir()
    (out / "acts.h5").write_bytes(b"not really a store")
    done = cli("sae", "pretrain", "--acts", out / "acts.h5", "--out", out, "--overwrite")
    refused = "--overwrite would delete" in done.err or "an input of this command" in done.err  # before any work
    assert done.code == 2 and refused and "acts.h5" in done.err
    assert (out / "acts.h5").is_file()


def test_prepare_run_deletes_out_and_its_companions_with_overwrite(tmp_path):
    from steering.cli.running import prepare_run

    out, checkpoints, source = tmp_path / "ft", tmp_path / "ft.checkpoints", tmp_path / "base"
    for folder in (out, checkpoints, source):
        folder.mkdir()
        (folder / "x").write_text("1")
    prepare_run(out, False, reads=[source], also=[checkpoints])  # a resume: all kept
    assert (out / "x").is_file() and (checkpoints / "x").is_file()
    prepare_run(out, True, reads=[source], also=[checkpoints])
    assert not out.exists() and not checkpoints.exists() and (source / "x").is_file()


# ----- help texts describe behaviour ------------------------------------------------------------------------
HISTORY = re.compile(
    r"\bissues? \d+|#\d{2,}|\b(19|20)\d\d-\d\d|/home/|/Users/|/work/|/tmp/|"
    r"~\s?\d+\s?(min|s)\b|\d+x slower|\d+x faster"
)


def _help_texts():
    from steering.cli import app

    root = typer.main.get_command(app)
    ctx = typer.Context(root, info_name="vla-steer")

    def walk(group, ctx):
        for name in group.list_commands(ctx):
            command = group.get_command(ctx, name)
            sub = typer.Context(command, info_name=name, parent=ctx)
            yield sub.command_path, command.help or ""
            for param in command.params:
                yield f"{sub.command_path} {param.name}", getattr(param, "help", None) or ""
            if hasattr(command, "commands"):
                yield from walk(command, sub)

    yield "vla-steer", root.help or ""
    yield from walk(root, ctx)


def test_help_texts_hold_no_dates_scores_issues_or_machine_paths():
    bad = [(where, text) for where, text in _help_texts() if HISTORY.search(text)]
    assert not bad, bad


def test_the_cli_sources_hold_no_issue_numbers_dates_or_machine_paths():
    for path in sorted(CLI_DIR.glob("*.py")):
        found = HISTORY.search(path.read_text())
        assert found is None, f"{path.name}: {found.group(0)!r}"


def test_every_command_that_shows_progress_has_quiet_and_every_run_has_overwrite():
    from steering.cli import app

    root = typer.main.get_command(app)
    ctx = typer.Context(root, info_name="vla-steer")
    runs = {
        "collect",
        "evaluate",
        "activations",
        "convert",
        "train-policy",
        "train-pi05",
        "prompt-test",
        "demo",
        "experiment run",
        "sae pretrain",
        "sae finetune",
        "sae sweep",
        "sae browse",
        "sae ship",
    }
    quiet_free = {
        "tasks",
        "models",
        "render-demo",
        "segment",
        "steer-spec",
        "entanglement",
        "report",
        "frontier",
        "functional",
        "findings",
        "sae frontier",
        "sae ship",
    }  # they show no progress

    def commands(group, ctx, prefix=()):
        for name in group.list_commands(ctx):
            command = group.get_command(ctx, name)
            if hasattr(command, "commands"):
                yield from commands(command, typer.Context(command, info_name=name, parent=ctx), (*prefix, name))
            else:
                yield " ".join((*prefix, name)), {opt for p in command.params for opt in getattr(p, "opts", [])}

    for name, opts in commands(root, ctx):
        assert ("--quiet" in opts) != (name in quiet_free), name
        assert ("--overwrite" in opts) == (name in runs), name


def test_a_shared_option_reads_the_same_in_every_command():
    from steering.cli import app

    root = typer.main.get_command(app)
    ctx = typer.Context(root, info_name="vla-steer")
    seen: dict[str, set] = {}

    def walk(group, ctx):
        for name in group.list_commands(ctx):
            command = group.get_command(ctx, name)
            if hasattr(command, "commands"):
                walk(command, typer.Context(command, info_name=name, parent=ctx))
                continue
            for param in command.params:
                for opt in getattr(param, "opts", []):
                    if opt in (
                        "--quiet",
                        "--overwrite",
                        "--workers",
                        "--batch",
                        "--threads",
                        "--seed",
                        "--executor",
                        "--address",
                        "--trust-remote-code",
                        "--unnorm-key",
                    ):
                        seen.setdefault(opt, set()).add(param.help)

    walk(root, ctx)
    assert {opt: len(helps) for opt, helps in seen.items()} == {opt: 1 for opt in seen}


def test_shared_options_are_annotated_types():
    from typing import get_origin

    from steering.cli import options as O

    for name in ("Quiet", "Overwrite", "Workers", "Batch", "Threads", "Seed", "Executor", "Address", "Model"):
        assert get_origin(getattr(O, name)) is Annotated, name
