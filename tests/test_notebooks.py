"""The analysis notebooks: committed executed (with their figures) from notebooks/make_notebooks.py's
cells, and they run top to bottom (tiny sizes) against the shipped tiny VLA."""

import importlib.util
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


REGENERATE = "regenerate with: .venv/bin/python notebooks/make_notebooks.py --execute"


def _generator():
    path = Path(__file__).resolve().parents[1] / "notebooks" / "make_notebooks.py"
    spec = importlib.util.spec_from_file_location("make_notebooks", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_four_notebooks_exist():
    assert [p.stem[:2] for p in NOTEBOOKS] == ["01", "02", "03", "04"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_notebook_is_the_generators_and_executed(path):
    generator = _generator()
    cells = dict(generator.NOTEBOOKS)[path.stem]
    committed = nbformat.read(path, as_version=4)
    wanted = generator.build(cells)
    assert [(c.cell_type, c.source) for c in committed.cells] == [(c.cell_type, c.source) for c in wanted.cells], (
        f"{path.name} differs from make_notebooks.py: {REGENERATE}"
    )
    code = [c for c in committed.cells if c.cell_type == "code"]
    assert all(c.get("execution_count") for c in code), f"{path.name} is not executed: {REGENERATE}"
    outputs = [o for c in code for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"], f"{path.name} holds an error output"
    assert any("image/png" in o.get("data", {}) for o in outputs), f"{path.name} shows no figure: {REGENERATE}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes(path, tmp_path, monkeypatch):
    monkeypatch.setenv("VLA_STEER_NOTEBOOK_QUICK", "1")
    monkeypatch.setenv("VLA_STEER_NOTEBOOK_WORK", str(tmp_path / "work"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    notebook = nbformat.read(path, as_version=4)
    NotebookClient(
        notebook, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    ).execute()
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert any(o.get("output_type") in ("stream", "display_data", "execute_result") for o in outputs)
