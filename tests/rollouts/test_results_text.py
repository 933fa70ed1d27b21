"""The prose of benchmarks/RESULTS.md agrees with the tables it summarises:
figures are recomputed from the tables, not copied from the text."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RESULTS = (ROOT / "benchmarks" / "RESULTS.md").read_text()


def section(text: str, title: str) -> str:
    """The `## ` section whose heading contains `title`, up to the next `## ` heading."""
    start = next(m.start() for m in re.finditer(r"^## .*$", text, re.M) if title in m.group(0))
    end = text.find("\n## ", start + 1)
    return text[start : end if end >= 0 else len(text)]


def prose(text: str) -> str:
    """The section's sentences: table rows and indented code blocks (commands, printouts) left out."""
    return " ".join(line for line in text.splitlines() if not line.startswith(("|", "    ")))


def table_rows(text: str, header_start: str) -> list[list[str]]:
    lines = text[text.index(header_start) :].splitlines()
    rows = []
    for line in lines[2:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return rows


def test_quoted_speed_ratios_are_the_closed_loop_tables():
    """The quickly/slowly ratios of the shipped policy that the N = 50 section states in its prose,
    and the ones its bootstrap script printed, are those of its table (ratios of the rounded per-cell
    means, so within 0.01 of the script's ratio)."""
    n50 = section(RESULTS, "The policy at N = 50")
    assert "495c7136" in n50.splitlines()[0]  # headed by the checkpoint it measured
    rows = table_rows(n50, "| cell | shipped success (95 % CI) | shipped mm/step [95 % CI] |")
    mm = {cell: float(disp.split()[0]) for cell, _, disp, *_ in rows}
    ratios = {
        cell[: -len("_quickly")]: mm[cell] / mm[cell.replace("_quickly", "_slowly")]
        for cell in mm
        if cell.endswith("_quickly")
    }
    assert set(ratios) == {"open_drawer", "stove_on", "bowl_on_plate"}
    flat = " ".join(prose(n50).split())
    printed = n50.split("    shipped:", 1)[1].split("    random:", 1)[0]
    for task, ratio in ratios.items():  # every task's ratio, the weakest included
        quoted = re.search(rf"([\d.]+)x on {task}", flat)
        assert quoted and abs(float(quoted.group(1)) - ratio) <= 0.011, (task, ratio, quoted and quoted.group(0))
        script = re.search(rf"{task} quickly/slowly displacement: ([\d.]+)x", printed)
        assert script and abs(float(script.group(1)) - ratio) <= 0.011, (task, ratio, script and script.group(0))
    assert "about 2.9x" not in flat


def test_cluster_prose_claims_agreement_only_where_the_layer_counts_agree():
    rows = table_rows(RESULTS, "| concept | method | neurons | layers (count) |")
    layers = {(concept, method): counts for concept, method, _, counts, _ in rows}
    concepts = {concept for concept, _ in layers}
    differ = {c for c in concepts if layers[(c, "kmeans")] != layers[(c, "knn")]}
    assert differ == {"slow", "up"}
    after = RESULTS[RESULTS.index("| up | knn |") :]
    paragraph = " ".join(after.split("\n\n")[1].split())
    for concept in differ:
        assert not re.search(rf"agree[^.]*\b{concept}\b", paragraph), concept
    for method in ("kmeans", "knn"):  # the text cites up's two profiles as tabled
        assert layers[("up", method)] in paragraph
