"""`vla-steer sae browse` on the shipped SAE and model over real collected demos, opened in
Debian's headless Chromium: the index loads cleanly, its search filters rows as the feature data
says it should, a feature page's images load, and the activations it shows are the SAE
encoder's on residuals captured again here."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest
import torch

from interp.models import checkpoint_path

MODEL = checkpoint_path("tiny-vla-default")
SHIPPED_SAE = MODEL.parent / "tiny-vla-default-saes" / "l2-instruction-topk32"
STRIDE, HELDOUT_EVERY, EXAMPLES = 6, 3, 4


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """3 tasks x 2 expert episodes at the model's 64 px, rendered by MuJoCo through the collector."""
    from rollouts.collect import CollectJob, collect

    root = tmp_path_factory.mktemp("browse_demos")
    for task, style in (("open_drawer", "quickly"), ("stove_on", "slowly"), ("bowl_on_plate", "high")):
        collect(CollectJob(task, style, 2, 3, root / f"{task}_{style}.hdf5", 64))
    return root


def exit_code(main, args: list[str]) -> int:
    with pytest.raises(SystemExit) as exit_info:  # typer exits, also on success
        main(args)
    return exit_info.value.code


@pytest.fixture(scope="module")
def site(demos, tmp_path_factory):
    from steering.cli import main

    out = tmp_path_factory.mktemp("browse") / "site"
    assert (
        exit_code(
            main,
            [
                "sae",
                "browse",
                "--sae",
                str(SHIPPED_SAE),
                "--model",
                "tiny-vla-default",
                "--demos",
                str(demos),
                "--out",
                str(out),
                "--pages",
                "3",
                "--examples",
                str(EXAMPLES),
                "--stride",
                str(STRIDE),
                "--heldout-every",
                str(HELDOUT_EVERY),
                "--steer-frames",
                "6",
                "--quiet",
            ],
        )
        == 0
    )
    return out


@pytest.fixture(scope="module")
def data(site):
    return json.loads((site / "features.json").read_text())


def visible_rows(tab) -> list[int]:
    return tab.evaluate(
        "() => Array.from(document.querySelectorAll('#features tbody tr'))"
        ".filter(r => !r.hidden).map(r => Number(r.dataset.index))"
    )


def expected_matches(features: list[dict], term: str) -> list[int]:
    """The search rule (see sae.browse_site), applied here to the feature data."""

    def words(f):
        texts = [t for t, _ in f["decoder_tokens"]] + f["fires_on"] + [f["concept"][0]]
        return {w for text in texts for w in re.findall(r"[a-z]+", text.lower())}

    return [f["index"] for f in features if any(w.startswith(term) for w in words(f))]


def test_index_loads_and_search_filters(site, data):
    from steering.screenshot import browser_tab

    features = data["features"]
    with browser_tab(site / "index.html") as (tab, errors):
        assert visible_rows(tab) == list(range(256))
        for term in ("drawer", "act", "quick"):
            tab.fill("#search", term)
            shown = visible_rows(tab)
            assert shown == expected_matches(features, term) and 0 < len(shown) < 256, term
            assert tab.inner_text("#shown") == str(len(shown))
        tab.fill("#search", "#17")
        assert visible_rows(tab) == [17]
        tab.fill("#search", "zzzz")
        assert visible_rows(tab) == []
        links = tab.evaluate("() => Array.from(document.querySelectorAll('#features a')).map(a => a.href)")
    assert not errors, errors
    assert len(links) == len(data["pages"]) == 3


def test_decoder_tokens_are_the_decoder_rows_through_the_lm_head(data):
    """Recomputed with the model's own final norm and LM head, not the toolkit's projection code."""
    from safetensors.torch import load_file

    from interp.adapters.inspect import load_adapter

    adapter = load_adapter(MODEL)
    lm = adapter.model.language_model
    w_dec = load_file(SHIPPED_SAE / "sae_weights.safetensors")["W_dec"]
    with torch.no_grad():
        top = lm.lm_head(lm.model.norm(w_dec)).topk(len(data["features"][0]["decoder_tokens"]), dim=1).indices
    for f in data["features"]:
        assert [t for t, _ in f["decoder_tokens"]] == [adapter.describe_token(int(i)) for i in top[f["index"]]]


def top_frame_values(z: np.ndarray, episode: np.ndarray, step: np.ndarray, n: int) -> np.ndarray:
    """Per feature, the ``n`` largest per-frame maxima (positive ones), over browsed episodes."""
    browsed = episode % HELDOUT_EVERY != HELDOUT_EVERY - 1
    frames = {}
    for row in np.flatnonzero(browsed):
        key = (episode[row], step[row])
        frames[key] = np.maximum(frames.get(key, 0.0), z[row])
    per_frame = np.stack(list(frames.values()))
    return -np.sort(-per_frame, axis=0)[:n]


def test_feature_page_images_load_and_show_the_encoders_top_activations(site, data, demos, tmp_path):
    from sae_lens import SAE

    from interp import activations as A
    from interp.adapters.inspect import load_adapter
    from steering.screenshot import browser_tab, page_images

    store = tmp_path / "acts.h5"
    A.collect_activations(load_adapter(MODEL), A.demo_frames(demos, STRIDE), 2, "instruction", store, dtype="float32")
    with A.ActivationStore(store) as s, torch.no_grad():
        z = SAE.load_from_disk(SHIPPED_SAE).encode(torch.from_numpy(s.read(0, s.n_rows))).numpy()
        expected = top_frame_values(z, s.index("episode"), s.index("step"), EXAMPLES)
    pages = [site / "features" / f"f{feature:04d}.html" for feature in data["pages"]]
    with browser_tab(pages[0]) as (tab, errors):
        for feature, page in zip(data["pages"], pages):
            tab.goto(page.as_uri())
            tab.wait_for_load_state("load")
            images = page_images(tab)
            shown = tab.evaluate(
                "() => Array.from(document.querySelectorAll('.act')).map(e => Number(e.dataset.value))"
            )
            assert len(images) == len(shown) > 0 and all(ok and width > 0 for _, ok, width in images), images
            want = expected[:, feature][expected[:, feature] > 0]
            np.testing.assert_allclose(shown, want, rtol=1e-4)
            assert tab.locator("svg").count() >= 1 and tab.locator("table.effect td").count() == 2 * 7
    assert not errors, errors


def test_batched_steering_equals_each_condition_alone(demos):
    """The browser steers many features in one batch, one row scope each; each row block must be
    what that intervention alone gives."""
    from interp.activations import demo_frames
    from interp.adapters.inspect import load_adapter
    from interp.interventions import SAEFeature, predict_actions
    from sae.browse import condition_actions, logged_steps
    from sae.io import load_sae

    adapter, sae = load_adapter(MODEL), load_sae(SHIPPED_SAE)
    frames = {(f.episode, f.step): f for f in demo_frames(demos, 20)}
    steps = logged_steps(frames, sorted(frames)[:4])
    conditions = [SAEFeature(2, sae, f, value, "instruction") for f, value in ((8, 40.0), (14, -40.0))]
    batched = condition_actions(adapter, steps, [None, *conditions])
    for c, condition in enumerate([None, *conditions]):
        np.testing.assert_allclose(batched[c], predict_actions(adapter, steps, condition), atol=1e-6)
    assert np.abs(batched[1:] - batched[0]).max() > 0  # the features do move the action


def test_refuses_an_sae_for_another_layer_and_a_non_empty_out(tmp_path, demos, capsys):
    from steering.cli import main

    other = tmp_path / "sae"
    shutil.copytree(SHIPPED_SAE, other)
    cfg = json.loads((other / "cfg.json").read_text())
    cfg["metadata"]["hook_layer"] = 9
    (other / "cfg.json").write_text(json.dumps(cfg))
    args = ["sae", "browse", "--sae", str(other), "--model", "tiny-vla-default", "--demos", str(demos), "--quiet"]
    assert exit_code(main, [*args, "--out", str(tmp_path / "site")]) == 2
    message = capsys.readouterr().err.strip()
    assert "cfg.json" in message and "hook_layer is 9" in message
    assert "0..3" in message and len(message.splitlines()) == 1 and not (tmp_path / "site").exists()
    from sae_lens import TopKTrainingSAE, TopKTrainingSAEConfig

    TopKTrainingSAE(TopKTrainingSAEConfig(d_in=64, d_sae=16, k=4)).save_inference_model(tmp_path / "narrow")
    assert (
        exit_code(main, [*args[:2], "--sae", str(tmp_path / "narrow"), *args[4:], "--out", str(tmp_path / "site")]) == 2
    )
    message = capsys.readouterr().err
    assert "d_in is 64; expected 128" in message and "narrow/cfg.json" in message
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "old.html").write_text("old")
    assert exit_code(main, [*args, "--out", str(tmp_path / "full")]) == 2
    assert "--overwrite" in capsys.readouterr().err
