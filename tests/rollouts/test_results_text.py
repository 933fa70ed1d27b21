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
    rows = table_rows(RESULTS, "| task | style | success (95 % Wilson CI) | displacement per step")
    mm = {(task, style): float(re.match(r"([\d.]+) mm", disp).group(1)) for task, style, _, disp, *_ in rows}
    ratios = {task: mm[(task, "quickly")] / mm[(task, "slowly")] for task, style in mm if style == "quickly"}
    assert set(ratios) == {"open_drawer", "stove_on", "bowl_on_plate"}
    flat = " ".join(README.split())
    for task, ratio in ratios.items():                      # every task's ratio, the weak one included
        assert f"{ratio:.2f}x on {task}" in flat, (task, ratio)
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
