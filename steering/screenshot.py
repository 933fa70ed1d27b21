"""Screenshots of the HTML pages the toolkit writes, in Debian's headless Chromium (Playwright).

The README's picture of an experiment report is made by this module from the current report
code, so it cannot drift from what `vla-steer report` writes::

    make demo                                    # writes runs/demo/experiment (and its report)
    .venv/bin/python -m steering.screenshot runs/demo/experiment --out docs/figures/report_screenshot.png

RUN may be an experiment run directory (its report is rebuilt first, from the current code) or an
HTML file (e.g. ``runs/demo/index.html``). Needs the ``[dev]`` extra (playwright) and the
``chromium`` system package (``make test`` installs both); nothing is downloaded.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from steering.experiment.report import build_report
from vla_steer.errors import VlaSteerError
from vla_steer.files import atomic_path

README_SCREENSHOT = Path(__file__).resolve().parents[1] / "docs" / "figures" / "report_screenshot.png"
DEFAULT_RUN = Path("runs/demo/experiment")
CHROMIUM_ARGS = (
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)


@dataclass
class PageCheck:
    """What the browser saw: every image (alt text, loaded, natural width) and console errors."""

    title: str
    images: list[tuple[str, bool, int]] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    @property
    def broken_images(self) -> list[str]:
        return [alt for alt, complete, width in self.images if not complete or width == 0]


def chromium() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        raise VlaSteerError(
            "chromium not found: install Debian's chromium package (`make test` does), e.g. apt-get install chromium"
        )
    return path


@contextmanager
def browser_tab(page: Path | str, width: int = 1280, height: int = 1000) -> Iterator[tuple[Any, list[str]]]:
    """``(tab, errors)``: ``page`` (an HTML file) loaded in a headless Chromium tab, and the console
    errors and uncaught exceptions it reports (the list keeps filling while the tab is used)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise VlaSteerError("playwright is not installed: pip install -e '.[dev]'") from None

    page = Path(page).resolve()
    if not page.is_file():
        raise VlaSteerError(f"page not found: {page}")
    executable = chromium()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, args=list(CHROMIUM_ARGS))
        try:
            tab = browser.new_page(viewport={"width": width, "height": height})
            errors: list[str] = []
            tab.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" else None)
            tab.on("pageerror", lambda exc: errors.append(str(exc)))
            tab.goto(page.as_uri())
            tab.wait_for_load_state("load")
            yield tab, errors
        finally:
            browser.close()


def page_images(tab: Any) -> list[tuple[str, bool, int]]:
    """Every image of the tab's page: ``(alt, complete, naturalWidth)``."""
    images = tab.evaluate("() => Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth])")
    return [tuple(i) for i in images]


def capture(tab: Any, path: Path | str, full_page: bool = False, attempts: int = 3) -> None:
    """Write ``tab``'s pixels to ``path`` as PNG. A headless Chromium without a GPU can miss the
    compositor frame a capture waits for when the machine is busy ("Unable to capture
    screenshot"); that capture is tried again after a pause, up to ``attempts`` times."""
    from playwright.sync_api import Error as PlaywrightError

    for attempt in range(1, attempts + 1):
        try:
            tab.screenshot(path=str(path), type="png", full_page=full_page)
            return
        except PlaywrightError as error:
            if "Unable to capture screenshot" not in str(error) or attempt == attempts:
                raise
            tab.wait_for_timeout(500 * attempt)


def screenshot(
    page: Path | str, png: Path | str | None = None, width: int = 1280, height: int = 1000, full_page: bool = False
) -> PageCheck:
    """Open ``page`` (an HTML file) in headless Chromium, wait for it to load, and write ``png``
    (the top ``width`` x ``height`` pixels, or the whole page) atomically. Returns what loaded."""
    with browser_tab(page, width, height) as (tab, errors):
        check = PageCheck(tab.title(), page_images(tab), errors)
        if png is not None:
            with atomic_path(Path(png)) as tmp:
                capture(tab, tmp, full_page)
    return check


def report_screenshot(run: Path | str = DEFAULT_RUN, out: Path | str = README_SCREENSHOT, **options) -> PageCheck:
    """Rebuild ``run``'s report with the current code (a run directory), then screenshot it (or
    screenshot ``run`` itself when it is an HTML file)."""
    run = Path(run)
    if run.is_dir():
        page = build_report(run)
    elif run.suffix == ".html":
        page = run
    else:
        raise VlaSteerError(
            f"{run}: expected an experiment run directory or an HTML file "
            "(run `make demo` first for the default, runs/demo/experiment)"
        )
    check = screenshot(page, out, **options)
    if check.broken_images or check.errors:
        raise VlaSteerError(f"{page}: {len(check.broken_images)} images did not load, console errors: {check.errors}")
    return check


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m steering.screenshot", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "run",
        nargs="?",
        default=str(DEFAULT_RUN),
        help="experiment run directory (its report is rebuilt) or an HTML file (default %(default)s)",
    )
    parser.add_argument("--out", default=str(README_SCREENSHOT), help="PNG to write (default: the README's)")
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=1000)
    parser.add_argument("--full-page", action="store_true", help="the whole page, not the top")
    args = parser.parse_args(argv)
    try:
        check = report_screenshot(args.run, args.out, width=args.width, height=args.height, full_page=args.full_page)
    except VlaSteerError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({check.title!r}, {len(check.images)} images loaded)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
