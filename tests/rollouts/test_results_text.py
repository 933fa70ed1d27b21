"""The prose of README.md and benchmarks/RESULTS.md agrees with the tables it summarises (issue 17,
section 3): figures are recomputed from the tables, not copied from the text."""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RESULTS = (ROOT / "benchmarks" / "RESULTS.md").read_text()
README = (ROOT / "README.md").read_text()


def table_rows(text: str, header_start: str) -> list[list[str]]:
    lines = text[text.index(header_start):].splitlines()
    rows = []
    for line in lines[2:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return rows


def test_readme_speed_ratios_are_the_closed_loop_tables():
    """The README's quickly/slowly ratios of the shipped policy are those of the N = 50 table (ratios
    of the rounded per-cell means, so within 0.01 of the bootstrap script's printed ratio)."""
    rows = table_rows(RESULTS, "| cell | shipped success (95 % CI) | shipped mm/step [95 % CI] |")
    mm = {cell: float(disp.split()[0]) for cell, _, disp, *_ in rows}
    ratios = {cell[:-len("_quickly")]: mm[cell] / mm[cell.replace("_quickly", "_slowly")]
              for cell in mm if cell.endswith("_quickly")}
    assert set(ratios) == {"open_drawer", "stove_on", "bowl_on_plate"}
    flat = " ".join(README.split())
    for task, ratio in ratios.items():                      # every task's ratio, the weakest included
        quoted = re.search(rf"([\d.]+)x on {task}", flat)
        assert quoted and abs(float(quoted.group(1)) - ratio) <= 0.011, (task, ratio, quoted and quoted.group(0))
    assert "about 2.9x" not in flat


def test_cluster_prose_claims_agreement_only_where_the_layer_counts_agree():
    rows = table_rows(RESULTS, "| concept | method | neurons | layers (count) |")
    layers = {(concept, method): counts for concept, method, _, counts, _ in rows}
    concepts = {concept for concept, _ in layers}
    differ = {c for c in concepts if layers[(c, "kmeans")] != layers[(c, "knn")]}
    assert differ == {"slow", "up"}
    after = RESULTS[RESULTS.index("| up | knn |"):]
    paragraph = " ".join(after.split("\n\n")[1].split())
    for concept in differ:
        assert not re.search(rf"agree[^.]*\b{concept}\b", paragraph), concept
    for method in ("kmeans", "knn"):                      # the text cites up's two profiles as tabled
        assert layers[("up", method)] in paragraph
