"""The look every HTML page of the toolkit shares (the experiment report, the SAE feature browser,
the demo's index page): one stylesheet and one page skeleton. Pages are self-contained: CSS and
scripts inline, nothing fetched, so they open from ``file://``."""

from __future__ import annotations

import html
from typing import Any

#: Shared rules: text, headings, tables, figures and the classes more than one page uses
#: (``meta`` / ``note`` prose, ``num`` right-aligned numbers, ``dim`` / ``ns`` greyed text,
#: ``up`` / ``down`` coloured changes, ``grid`` a wrapping row of figures, ``missing`` a gap).
STYLESHEET = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;line-height:1.45;margin:2rem auto;
max-width:1200px;padding:0 1rem;color:#222}
h1{font-size:1.6rem;margin-bottom:.2rem} h2{margin-top:2rem;border-bottom:1px solid #ddd;padding-bottom:.2rem}
.meta{color:#555} .note{font-size:.85rem;color:#555;max-width:62rem}
table{border-collapse:collapse;font-size:.86rem;margin:.6rem 0}
th,td{border-bottom:1px solid #eee;padding:.3rem .6rem;text-align:left;vertical-align:top} th{background:#f6f6f6}
.num{text-align:right;font-variant-numeric:tabular-nums} .dim,.ns{color:#888}
.up{color:#0a7d32} .down,.missing{color:#b3261e}
.grid{display:flex;flex-wrap:wrap;gap:1rem;align-items:flex-start} figure{margin:0}
figcaption{font-size:.8rem;color:#555} img{max-width:100%}
"""


def esc(value: Any) -> str:
    """``value`` as HTML text (quotes escaped too, so it is safe inside attributes)."""
    return html.escape(str(value), quote=True)


def html_page(title: str, body: str, css: str = "", script: str = "") -> str:
    """A whole page: the shared :data:`STYLESHEET` then the page's own ``css``, ``body``, and
    ``script`` inline at the end of the body."""
    tail = f"<script>{script}</script>" if script else ""
    return (
        f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>{esc(title)}</title>"
        f"<style>{STYLESHEET}{css}</style></head><body>{body}{tail}</body></html>\n"
    )
