"""The pages of the SAE feature browser (:mod:`sae.browse` computes what they show).

A static site that works from ``file://``: ``index.html`` (the feature list and its search box,
plain inline JS), ``features/fNNNN.html`` (one page per feature with a page), ``frames/*.png``
(the agentview images of the examples, shared between pages) and ``features.json`` (the data).
CSS, JS and charts (inline SVG) are inline; nothing is fetched.

Search (the index's box): whitespace-separated terms, all must match. A term of digits (``12``,
``#12``) matches the feature index exactly; any other term matches a row whose keywords (the
lower-cased letter runs of its top decoder tokens, the tokens it fires on and its concept
word, see :func:`keywords`) include a word starting with it.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from interp.interventions import ACTION_AXES
from vla_steer.html import esc, html_page


@dataclass
class Feature:
    index: int
    token_density: float  # fraction of browsed tokens (rows) where it fires
    frame_density: float  # fraction of browsed frames where it fires on some token
    max_act: float
    decoder_tokens: list[tuple[str, float]]
    concept: tuple[str, float]  # nearest concept word and its cosine
    fires_on: list[str] = field(default_factory=list)  # tokens of its highest-activating rows
    examples: list[dict[str, Any]] = field(default_factory=list)
    histogram: dict[str, Any] | None = None
    steering: dict[str, Any] | None = None

    @property
    def live(self) -> bool:
        return self.token_density > 0


@dataclass
class BrowseData:
    features: list[Feature]
    pages: list[int]  # indices of the features with a page
    layer: int
    positions: str
    browse_frames: int
    steer_frames: int
    steer_episodes: int
    config: Any  # sae.browse.BrowseConfig
    images: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)  # (episode, step) -> RGB


#: The browser's own rules on top of the shared stylesheet: denser text, token chips, example cards.
BROWSE_CSS = """
body{font-size:14px} h2{font-size:1.1em;margin:1.2em 0 .4em}
.tok{display:inline-block;padding:0 3px;margin:1px;border-radius:3px}.peak{outline:2px solid #c0392b}
.cards{display:flex;flex-wrap:wrap;gap:12px}.card{border:1px solid #ddd;border-radius:6px;padding:8px;width:260px}
.card img{width:128px;height:128px;image-rendering:pixelated;float:left;margin-right:8px}
.card .act{font-weight:600}.meta{font-size:12px}.pos{background:#e8f4ea}.neg{background:#fbe9e7}
input#search{font-size:15px;padding:4px 8px;width:28em}.sig{font-weight:700}
"""

SEARCH_JS = """
const box = document.getElementById('search');
function filterRows() {
  const terms = box.value.toLowerCase().split(/\\s+/).filter(Boolean);
  let shown = 0;
  for (const row of document.querySelectorAll('#features tbody tr')) {
    const words = row.dataset.keys.split(' ');
    const ok = terms.every(t => /^#?\\d+$/.test(t) ? row.dataset.index === t.replace('#', '')
                                                  : words.some(w => w.startsWith(t)));
    row.hidden = !ok;
    if (ok) shown++;
  }
  document.getElementById('shown').textContent = shown;
}
box.addEventListener('input', filterRows);
"""


def page_name(index: int) -> str:
    return f"f{index:04d}.html"


def frame_name(episode: int, step: int) -> str:
    return f"e{episode}_s{step}.png"


def keywords(feature: Feature) -> list[str]:
    """The words the search box matches a feature by (letters only, so digits mean an index)."""
    texts = [t for t, _ in feature.decoder_tokens] + feature.fires_on + [feature.concept[0]]
    return sorted({w for text in texts for w in re.findall(r"[a-z]+", text.lower())})


def document(title: str, body: str, script: str = "") -> str:
    return html_page(title, body, BROWSE_CSS, script)


def token_chips(tokens: Sequence[Sequence[Any]]) -> str:
    """Decoder-direction tokens as chips, their logit on hover."""
    return " ".join(f"<span class=tok style='background:#eef' title='logit {v:.3g}'>{esc(t)}</span>" for t, v in tokens)


# ---- the index ------------------------------------------------------------------------------
def index_row(feature: Feature, has_page: bool) -> str:
    name = f"<a href='features/{page_name(feature.index)}'>#{feature.index}</a>" if has_page else f"#{feature.index}"
    tokens = token_chips(feature.decoder_tokens[:5])
    concept, cos = feature.concept
    return (
        f"<tr data-index='{feature.index}' data-keys='{esc(' '.join(keywords(feature)))}'"
        f"{'' if feature.live else ' class=dim'}><td>{name}</td>"
        f"<td class=num>{feature.token_density:.3f}</td><td class=num>{feature.frame_density:.3f}</td>"
        f"<td class=num>{feature.max_act:.3g}</td><td>{esc(concept)} <span class=dim>{cos:.2f}</span></td>"
        f"<td>{esc(', '.join(feature.fires_on))}</td><td>{tokens}</td></tr>"
    )


def header(data: BrowseData, sources: Mapping[str, str]) -> str:
    live = sum(f.live for f in data.features)
    return (
        f"<h1>SAE feature browser</h1><p class=meta>SAE {esc(sources['sae'])} on {esc(sources['model'])}, "
        f"layer {data.layer} residual at {esc(data.positions)} positions; {len(data.features)} features, "
        f"{live} live, {len(data.pages)} with a page; {data.browse_frames} browsed frames from "
        f"{esc(sources['demos'])}, steering on {data.steer_frames} frames of {data.steer_episodes} held-out "
        f"episodes.</p>"
    )


def index_page(data: BrowseData, sources: Mapping[str, str]) -> str:
    pages = set(data.pages)
    rows = "".join(index_row(f, f.index in pages) for f in data.features)
    body = (
        header(data, sources)
        + "<p><input id=search type=search placeholder='search: top token, concept word or #index' "
        f"autofocus> <span id=shown>{len(data.features)}</span> shown</p>"
        "<table id=features><thead><tr><th>feature</th><th>token density</th><th>frame density</th>"
        "<th>max act</th><th>concept (cos)</th><th>fires on</th><th>top decoder tokens</th></tr></thead>"
        f"<tbody>{rows}</tbody></table>"
    )
    return document("SAE feature browser", body, SEARCH_JS)


# ---- charts ---------------------------------------------------------------------------------
def histogram_svg(hist: Mapping[str, Any], width: int = 360, height: int = 120) -> str:
    counts = np.asarray(hist["counts"], dtype=float)
    edges = hist["edges"]
    bar = width / len(counts)
    top = counts.max() or 1.0
    bars = "".join(
        f"<rect x='{i * bar:.1f}' y='{height - 18 - c / top * (height - 24):.1f}' width='{bar - 1:.1f}' "
        f"height='{c / top * (height - 24):.1f}' fill='#4C72B0'><title>{edges[i]:.3g}-{edges[i + 1]:.3g}: "
        f"{int(c)}</title></rect>"
        for i, c in enumerate(counts)
    )
    axis = (
        f"<text x='0' y='{height - 4}' font-size='11'>{edges[0]:.3g}</text>"
        f"<text x='{width}' y='{height - 4}' font-size='11' text-anchor='end'>{edges[-1]:.3g}</text>"
    )
    return (
        f"<svg width='{width}' height='{height}' role=img aria-label='activation histogram'>{bars}{axis}</svg>"
        f"<div class=meta>nonzero activations: {hist['fired']} of {hist['total']} browsed tokens "
        f"(tallest bar {int(top)})</div>"
    )


# ---- a feature's page -----------------------------------------------------------------------
def token_spans(tokens: Sequence[Sequence[Any]], peak: int, scale: float) -> str:
    spans = []
    for i, (text, value) in enumerate(tokens):
        shade = min(1.0, value / scale) if scale > 0 else 0.0
        cls = "tok peak" if i == peak else "tok"
        spans.append(
            f"<span class='{cls}' style='background:rgba(230,126,34,{shade:.2f})' "
            f"title='{value:.4g}'>{esc(text)}</span>"
        )
    return "".join(spans)


def example_card(ex: Mapping[str, Any], scale: float) -> str:
    alt = f"episode {ex['episode']} step {ex['step']}"
    return (
        f"<div class=card><img src='../frames/{frame_name(ex['episode'], ex['step'])}' alt='{esc(alt)}'>"
        f"<div>activation <span class=act data-value='{ex['value']!r}'>{ex['value']:.4f}</span></div>"
        f"<div class=meta>{esc(ex['task'])}, {esc(alt)}, token position {ex['position']}</div>"
        f"<div style='clear:both'>{token_spans(ex['tokens'], ex['peak'], scale)}</div>"
        f"<div class=meta>{esc(ex['instruction'])}</div>{source_line(ex.get('frame'))}</div>"
    )


def source_line(ref: Mapping[str, Any] | None) -> str:
    """The frame's place in its demonstrations: v3 episode_index / frame_index, or the HDF5 demo key
    and step (none for pages made before sources were recorded)."""
    if not ref:
        return ""
    where = (
        f"episode_index {ref['episode_index']}, frame_index {ref['frame_index']}"
        if "episode_index" in ref
        else f"{ref['demo']}, step {ref['step']}"
    )
    return f"<div class='meta source' title='{esc(ref['source'])}'>{esc(Path(ref['source']).name)}: {esc(where)}</div>"


def effect_cell(effect: Mapping[str, list[float]], dim: int) -> str:
    mean, low, high = effect["mean"][dim], effect["low"][dim], effect["high"][dim]
    excludes_zero = bool(low > 0 or high < 0)  # nan bounds compare False: not marked
    cls = ("pos" if mean > 0 else "neg" if mean < 0 else "") + (" sig" if excludes_zero else "")
    return f"<td class='num {cls}'>{mean:+.4f}<br><span class=dim>[{low:+.4f}, {high:+.4f}]</span></td>"


def effect_table(steering: Mapping[str, Any], n_frames: int) -> str:
    dims = len(steering["plus"]["mean"])
    head = "".join(f"<th>{a}</th>" for a in ACTION_AXES[:dims])
    rows = "".join(
        f"<tr><th>{label} {steering['alpha']:.3g}</th>"
        f"{''.join(effect_cell(steering[key], d) for d in range(dims))}</tr>"
        for key, label in (("plus", "set to +"), ("minus", "set to -"))
    )
    return (
        f"<table class=effect><thead><tr><th></th>{head}</tr></thead><tbody>{rows}</tbody></table>"
        f"<p class=meta>Mean change of the action (steered - unsteered) per dimension over {n_frames} held-out "
        "frames, open loop; 95 % percentile bootstrap interval over frames (frames of one episode are "
        "correlated, so the intervals are optimistic). Bold: the interval excludes 0.</p>"
    )


def feature_nav(index: int, pages: Sequence[int]) -> str:
    at = pages.index(index)
    prev = f"<a href='{page_name(pages[at - 1])}'>&larr; #{pages[at - 1]}</a>" if at > 0 else ""
    nxt = f"<a href='{page_name(pages[at + 1])}'>#{pages[at + 1]} &rarr;</a>" if at + 1 < len(pages) else ""
    return f"<p><a href='../index.html'>all features</a> {prev} {nxt}</p>"


def feature_page(feature: Feature, data: BrowseData) -> str:
    tokens = token_chips(feature.decoder_tokens)
    cards = "".join(example_card(ex, feature.max_act) for ex in feature.examples)
    body = (
        feature_nav(feature.index, data.pages)
        + f"<h1>Feature #{feature.index}</h1><p class=meta>fires on {feature.token_density:.2%} of browsed "
        f"tokens, {feature.frame_density:.2%} of frames; max activation {feature.max_act:.4g}; nearest "
        f"concept {esc(feature.concept[0])} (cos {feature.concept[1]:.2f})</p>"
        f"<h2>Decoder direction: top vocabulary tokens</h2><p>{tokens}</p><p class=meta>W_dec row through "
        "the final norm and the unembedding (logit lens).</p>"
        f"<h2>Activation histogram</h2>{histogram_svg(feature.histogram)}"
        f"<h2>Effect on the action</h2>{effect_table(feature.steering, data.steer_frames)}"
        f"<h2>Top-activating frames</h2><div class=cards>{cards}</div>"
    )
    return document(f"SAE feature #{feature.index}", body)


# ---- files ----------------------------------------------------------------------------------
def write_frames(images: Mapping[tuple[int, int], np.ndarray], out: Path) -> None:
    from PIL import Image

    out.mkdir()
    for (episode, step), image in images.items():
        Image.fromarray(np.asarray(image, dtype=np.uint8)).save(out / frame_name(episode, step), optimize=True)


def features_json(data: BrowseData, sources: Mapping[str, str]) -> dict[str, Any]:
    from dataclasses import asdict

    return {
        "sources": dict(sources),
        "layer": data.layer,
        "positions": data.positions,
        "pages": data.pages,
        "config": asdict(data.config),
        "features": [asdict(f) for f in data.features],
    }


def write_site(data: BrowseData, out: Path, sources: Mapping[str, str]) -> Path:
    """Write every file of the site into ``out`` (an empty directory); returns the index page."""
    write_frames(data.images, out / "frames")
    (out / "features").mkdir()
    for index in data.pages:
        (out / "features" / page_name(index)).write_text(feature_page(data.features[index], data), encoding="utf-8")
    (out / "features.json").write_text(json.dumps(features_json(data, sources)) + "\n", encoding="utf-8")
    (out / "index.html").write_text(index_page(data, sources), encoding="utf-8")
    return out / "index.html"
