"""The HTML report opens in a real headless Chromium: every image loads, no console errors."""

import json
import os
import shutil
from pathlib import Path

import pytest
import yaml

from steering.experiment.report import build_report, per_task_markdown
from steering.experiment.run import run_experiment
from steering.experiment.validation import load_spec
from steering.screenshot import browser_tab, capture, page_images

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# Set VLA_STEER_SCREENSHOT=path to keep the screenshot. The README's picture is the demo's report,
# drawn by `python -m steering.screenshot runs/demo/experiment` (steering/screenshot.py).
SCREENSHOT = os.environ.get("VLA_STEER_SCREENSHOT")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    spec = {
        "name": "report-test",
        "model": "expert",
        "tasks": ["stove_on", "bowl_on_plate"],
        "episodes": 2,
        "max_steps": 150,
        "gifs": 1,
        "image_size": 48,
        "conditions": [{"name": "unsteered", "type": "unsteered"}],
    }
    (root / "spec.yaml").write_text(yaml.safe_dump(spec))
    run_experiment(load_spec(root / "spec.yaml"), root / "run", workers=1, quiet=True)
    return build_report(root / "run")


def test_report_is_self_contained(report):
    text = report.read_text()
    assert "<table>" in text and "data:image/png;base64," in text and "data:image/gif;base64," in text
    assert "src='http" not in text and 'src="http' not in text  # nothing fetched from anywhere


def test_report_renders_in_headless_chromium(report, tmp_path):
    assert CHROMIUM, "Debian's chromium is required (make test installs it)"
    with browser_tab(report, height=900) as (tab, errors):
        images = page_images(tab)
        assert len(images) >= 4
        broken = [alt for alt, complete, width in images if not complete or width == 0]
        assert not broken, f"images that did not load: {broken}"
        assert tab.locator("h1").inner_text().startswith("vla-steer experiment")
        capture(tab, tmp_path / "report.png")
    assert not errors, errors
    assert (tmp_path / "report.png").stat().st_size > 10_000
    if SCREENSHOT:
        Path(SCREENSHOT).write_bytes((tmp_path / "report.png").read_bytes())


class _TabThatMissesFrames:
    """Raises Chromium's missed-frame error ``misses`` times, then writes the file."""

    def __init__(self, misses, message="Page.screenshot: Protocol error: Unable to capture screenshot"):
        self.misses, self.message, self.pauses = misses, message, []

    def screenshot(self, path, type, full_page):
        from playwright.sync_api import Error

        if self.misses:
            self.misses -= 1
            raise Error(self.message)
        Path(path).write_bytes(b"png")

    def wait_for_timeout(self, ms):
        self.pauses.append(ms)


def test_a_missed_compositor_frame_is_captured_again_and_other_errors_are_not(tmp_path):
    from playwright.sync_api import Error

    tab = _TabThatMissesFrames(misses=2)
    capture(tab, tmp_path / "a.png")
    assert (tmp_path / "a.png").read_bytes() == b"png" and tab.pauses == [500, 1000]
    with pytest.raises(Error, match="Unable to capture"):
        capture(_TabThatMissesFrames(misses=3), tmp_path / "b.png")
    other = _TabThatMissesFrames(misses=1, message="Target page, context or browser has been closed")
    with pytest.raises(Error, match="closed"):
        capture(other, tmp_path / "c.png")
    assert other.pauses == []


def test_the_per_task_table_pairs_each_task_with_unsteered_on_the_same_seeds(report, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(report.parent, run)
    episodes = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    steered = []
    for e in episodes:  # stove_on 1.5x as fast, bowl_on_plate unchanged, one stove_on episode lost
        scale = 1.5 if e["task"] == "stove_on" else 1.0
        metrics = {**e["metrics"], "displacement_per_step": e["metrics"]["displacement_per_step"] * scale}
        lost = e["task"] == "stove_on" and e["episode"] == 0
        steered.append(
            {
                **e,
                "condition": "faster",
                "condition_name": "faster",
                "condition_type": "vector",
                "metrics": metrics,
                "success": False if lost else e["success"],
            }
        )
    (run / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes + steered))
    (run / "summary.json").unlink()
    table = per_task_markdown(run)
    row = next(line for line in table.splitlines() if line.startswith("| faster |"))
    cells = [c.strip() for c in row.strip("|").split("|")][1:]
    header = next(line for line in table.splitlines() if line.startswith("| condition |"))
    tasks = [c.strip() for c in header.strip("|").split("|")][1:]
    by_task = dict(zip(tasks, cells))

    def wins(task: str, steered_side: bool = False) -> int:
        return sum(
            bool(e["success"]) and not (steered_side and e["episode"] == 0) for e in episodes if e["task"] == task
        )

    assert by_task["stove_on"].startswith("+50.0 % [")  # the mean difference is half the control mean
    assert by_task["stove_on"].endswith(f"· {wins('stove_on', True)}/{wins('stove_on')}")
    assert by_task["bowl_on_plate"].startswith("+0.0 %")
    assert by_task["bowl_on_plate"].endswith(f"· {wins('bowl_on_plate')}/{wins('bowl_on_plate')}")
    with pytest.raises(Exception, match="expected one of displacement_per_step, peak_carry_height"):
        per_task_markdown(run, "speed")
