"""reports/index.html: the report stage's self-contained page, from the tiny run (evaluate, then
report with --html), checked as HTML and in a real headless Chromium."""

from __future__ import annotations

import re

import chromium
import cv2
import numpy as np
import pytest
import yaml
from conftest import repo_params, tiny_params

N_EVENTS, N_FRAMES = 4, 5


@pytest.fixture(scope="module")
def report(tiny_run, tmp_path_factory):
    """evaluate and report (with --html) of the tiny run into a temporary project folder."""
    from affordtissue.cli import main
    from affordtissue.config import apply_overrides, thaw

    d = tmp_path_factory.mktemp("report")
    params = thaw(apply_overrides(tiny_params(), {"data.input": str(tiny_run.synth_dir / "index.csv"),
                                                  "data.root": str(tiny_run.synth_dir)}))
    # conftest.tiny_params' stages name only swin3d_t, r3d_18 and pixels; params need every encoder's
    params["vision_encoder"]["stages"] = {**repo_params()["vision_encoder"]["stages"],
                                          **params["vision_encoder"]["stages"]}
    (d / "params.yaml").write_text(yaml.safe_dump(params))
    m, figs = d / "metrics", d / "reports" / "figures"
    assert main(["evaluate", "--params", str(d / "params.yaml"), "--samples", str(tiny_run.samples),
                 "--stores", str(tiny_run.root), "--manifest", str(tiny_run.manifest),
                 "--checkpoint", str(tiny_run.checkpoint), "--out", str(m / "full.json"),
                 "--frames-out", str(m / "full_frames.csv"), "--curve-out", str(m / "pck_by_time.csv"),
                 "--predictions", str(d / "pred.npz"), "--figure", str(figs / "predictions.png")]) == 0
    assert main(["report", "--params", str(d / "params.yaml"), "--metrics", str(m), "--figures", str(figs),
                 "--results", str(d / "reports" / "results.md"), "--ablations", str(d / "reports" / "ablations.md"),
                 "--chart", str(d / "reports" / "ablations.csv"), "--html", str(d / "reports" / "index.html"),
                 "--checkpoint", str(tiny_run.checkpoint), "--frames", str(m / "full_frames.csv"),
                 "--manifest", str(tiny_run.manifest), "--strip-events", str(N_EVENTS), "--strip-frames", str(N_FRAMES)]) == 0
    return d / "reports" / "index.html"


def test_the_page_is_self_contained_and_holds_tables_figures_and_strips(report):
    text = report.read_text()
    assert text.startswith("<!DOCTYPE html>")
    assert not re.search(r"<script|<link|@import|url\(", text, re.I)  # no script, no external style
    srcs = re.findall(r'<img src="([^"]*)"', text)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert not re.search(r'(src|href)="(?!data:|#)', text)  # nothing to fetch, only in-page links
    import base64

    for s in srcs:  # every image is a PNG that decodes
        img = cv2.imdecode(np.frombuffer(base64.b64decode(s.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.size
    # The tables of results.md and ablations.md, the predictions figure, and the strips.
    assert "<table>" in text and "main model (<code>adaln</code> decoder" in text and "seed of <code>train.seed</code>" in text
    assert "Per tool-action pair (main model)" in text and "No <code>full</code> variant was run." in text
    # the main model's event interval, from evaluate's per-frame CSV (no priors' CSV here: no verdicts)
    assert "Uncertainty over events" in text and "PCK@0.1 [95%]" in text and "Main model minus" not in text
    assert 'alt="predictions"' in text and "predictions.png not found" not in text
    assert "contact_sheet.png not found" in text  # the tiny run draws no contact sheet: said, not a broken <img>
    from affordtissue.pipeline.report import pick_events

    events = pick_events(report.parents[1] / "metrics" / "full_frames.csv", N_EVENTS)
    assert len(re.findall(r"<h3>", text)) == len(events) >= 2
    cells = re.findall(r'monitor: <span class="(inside|outside|unknown)">', text)
    assert len(cells) == len(events) * N_FRAMES, len(cells)
    assert "unknown" not in cells[N_FRAMES - 1::N_FRAMES]  # the synthetic tips are known
    assert "s before onset" in text and "peak 0." in text


def test_strip_frames_are_prediction_frames_before_the_onset(tiny_run):
    from affordtissue.data.manifest import load_tips
    from affordtissue.inference.predictor import AffordancePredictor
    from affordtissue.inference.safety import MonitorConfig
    from affordtissue.inference.strips import event_strip

    predictor = AffordancePredictor.from_checkpoint(tiny_run.checkpoint)
    ev = next(e for e in tiny_run.events if e.split == "test")
    tips = load_tips(ev)
    assert tips.ndim == 2 and tips.shape == (ev.onset_frame + 2, 2)  # 32 frames: onset 30 + 0.2 s at 10 fps
    frames = event_strip(predictor, ev, 4, tips, MonitorConfig(refresh_every=2))
    assert len(frames) >= 2 and np.isfinite(tips[frames[-1].frame]).all()
    for f in frames:
        assert f.frame < ev.onset_frame and f.state.refreshed and f.state.prediction_age == 0
        known = bool(np.isfinite(tips[f.frame]).all())  # the tip is recorded where it is in view
        assert f.state.status in (("inside", "outside") if known else ("unknown",))
        assert f.image.shape == (ev.height, ev.width, 3)
        assert f.s_before_onset == pytest.approx((ev.onset_frame - f.frame) / ev.fps)


@pytest.mark.skipif(chromium.chromium() is None, reason="no chromium on PATH (Debian: apt-get install chromium)")
def test_the_page_renders_in_headless_chromium(report, tmp_path):
    with chromium.Browser() as b:
        got = b.load(report.as_uri(), width=1280, height=900,
                     expression="[document.querySelectorAll('table').length, document.querySelectorAll('.strip').length]")
    assert got.errors == [], got.errors
    assert got.images and all(complete and w > 0 and h > 0 for _, complete, w, h in got.images), got.images
    assert got.value[0] >= 2 and got.value[1] >= 2
    # no horizontal overflow at 1280 px, and strip thumbnails wide enough to read the tip
    for width in (1280, 1920):
        with chromium.Browser() as b:
            fit = b.load(report.as_uri(), width=width, height=900, expression=(
                "[document.documentElement.scrollWidth, window.innerWidth, "
                "Math.min(...Array.from(document.querySelectorAll('.cell img')).map(i => i.getBoundingClientRect().width))]"))
        scroll, inner, thumb = fit.value
        assert scroll <= inner, (width, scroll, inner)
        assert thumb >= 300, (width, thumb)
    shot = cv2.imdecode(np.frombuffer(got.screenshot, np.uint8), cv2.IMREAD_COLOR)
    assert shot.shape[:2] == (900, 1280)
    assert len(np.unique(shot.reshape(-1, 3), axis=0)) > 50  # not blank: text, tables, images


def test_wide_page_images_are_downscaled_and_narrow_ones_kept():
    from affordtissue.evaluation.figures import encode_png
    from affordtissue.pipeline.report import PAGE_IMAGE_WIDTH, page_png

    wide = encode_png(np.random.default_rng(0).integers(0, 255, (600, 4000, 3), dtype=np.uint8))
    small = page_png(wide)
    img = cv2.imdecode(np.frombuffer(small, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape[1] == PAGE_IMAGE_WIDTH and img.shape[0] == 240 and len(small) < len(wide) / 4
    narrow = encode_png(np.zeros((50, 80, 3), np.uint8))
    assert page_png(narrow) == narrow
