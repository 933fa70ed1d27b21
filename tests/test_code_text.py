"""Code, comments, docstrings, --help texts and shipped presets describe behaviour: history (dates,
issue numbers) lives in CHANGELOG.md and benchmarks/RESULTS.md, and no shipped file names a path of
the machine it was made on."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("vla_steer", "rollouts", "interp", "sae", "steering", "benchmarks", "tests", "notebooks")
HISTORY = {
    "an issue number": re.compile(r"\bissues? #?\d+\b", re.IGNORECASE),
    "a date": re.compile(r"\b20\d\d-[01]\d-[0-3]\d\b"),
    "a machine path": re.compile(r"(?<![\w.])/(?:root|work|home)/\w"),
}


def shipped_text_files() -> list[Path]:
    files = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*")):
            if path.suffix in (".py", ".yaml", ".yml", ".sh") and "checkpoints" not in path.parts:
                files.append(path)
    return files


def test_the_scan_sees_the_code():
    names = {p.relative_to(ROOT).as_posix() for p in shipped_text_files()}
    assert "steering/experiment/run.py" in names and "tests/test_code_text.py" in names
    assert any(n.startswith("steering/presets/") and n.endswith(".yaml") for n in names)


@pytest.mark.parametrize("what", sorted(HISTORY))
def test_no_history_in_code(what):
    pattern = HISTORY[what]
    hits = []
    for path in shipped_text_files():
        if path == Path(__file__).resolve():
            continue
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if pattern.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()[:100]}")
    assert not hits, f"{what} in code (history goes to CHANGELOG.md / RESULTS.md):\n" + "\n".join(hits[:40])


def test_the_patterns_catch_what_they_name():
    assert HISTORY["an issue number"].search("as issue 15's goal says")
    assert HISTORY["a date"].search("measured on 2026-12-19")
    assert HISTORY["a machine path"].search("tuned in /root/runs/x")
    assert not HISTORY["a machine path"].search("runs/demo/index.html")
