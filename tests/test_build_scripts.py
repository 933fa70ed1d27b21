"""The shipped build scripts: each parses, and runs its body from a function called on its last line
(bash reads a script as it runs, so an edit to a script that is running would change what it does);
and the experiment specs the benchmark scripts run parse."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from steering.experiment.validation import parse_spec, read_spec_file

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.relative_to(ROOT) for p in [*ROOT.glob("benchmarks/*/*.sh"), *ROOT.glob("steering/presets/*/*.sh")])


def test_there_are_scripts_to_check() -> None:
    assert Path("benchmarks/functional_entanglement/build.sh") in SCRIPTS and len(SCRIPTS) >= 7


@pytest.mark.parametrize("script", SCRIPTS, ids=str)
def test_a_build_script_parses_and_runs_from_a_function(script: Path) -> None:
    assert subprocess.run(["bash", "-n", str(ROOT / script)], capture_output=True).returncode == 0
    lines = (ROOT / script).read_text().rstrip("\n").splitlines()
    assert lines[-1] == 'main "$@"' and "main() {" in lines


def test_a_study_script_refuses_an_unknown_model_by_name() -> None:
    done = subprocess.run(
        ["bash", "benchmarks/functional_entanglement/build.sh", "no-such-model"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and "no-such-model: expected tiny-vla-default or tiny-pi05-default" in done.stderr


BENCHMARK_SPECS = sorted(p.relative_to(ROOT) for p in ROOT.glob("benchmarks/*/*.yaml"))


@pytest.mark.parametrize("spec", BENCHMARK_SPECS, ids=str)
def test_a_benchmark_experiment_spec_parses_as_its_script_writes_it(spec: Path, tmp_path: Path) -> None:
    """Each spec a benchmark script runs, with the shipped presets' folder put where it says PRESETS/
    (as benchmarks/preset_windows/build.sh does): keys, grid and the steering spec files it names."""
    presets = ROOT / "steering" / "presets" / "tiny-vla-default"
    written = tmp_path / spec.name
    written.write_text((ROOT / spec).read_text().replace("PRESETS/", f"{presets}/"))
    grid = list(parse_spec(read_spec_file(written), written).grid())
    assert grid[0].condition == "unsteered" and len(grid) > 1


def test_the_paper_question_script_refuses_an_unknown_size_by_name() -> None:
    done = subprocess.run(
        ["bash", "benchmarks/paper_question/build.sh", "tiny-vla-default"],
        cwd=ROOT,
        env={"PATH": "/usr/bin:/bin", "SIZE": "huge"},
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and "SIZE=huge: expected full or micro" in done.stderr


def test_the_probe_variant_is_refused_where_it_has_no_spec() -> None:
    done = subprocess.run(
        ["bash", "benchmarks/functional_entanglement/build.sh", "tiny-pi05-default", "/nonexistent/work"],
        cwd=ROOT,
        env={"PATH": "/usr/bin:/bin", "PROBE": "1"},
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and "tiny-pi05-default-probe.yaml: no such spec" in done.stderr
    assert not Path("/nonexistent/work").exists()
