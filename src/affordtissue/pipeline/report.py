"""The `report` stage: reports/results.md and reports/ablations.md (`evaluation.report`), and
with `--html` one self-contained page, reports/index.html (`evaluation.html`).

The event intervals read evaluate's per-frame CSV (`--frames`), the baselines' (in `--metrics`:
baselines_frames.csv, paired with evaluate's by sample_id) and the ablate runs' "frames".

The page holds the two reports' tables and figures, and for `--strip-events` test events (the
events evaluate scored, from its per-frame CSV, one per tool-action pair first) a strip of
`--strip-frames` frames before the onset with the predicted heatmap, its region, the annotated
region and the safety monitor's verdict (`inference.strips`: the checkpoint's predictor run
live, through the monitor). The monitor needs the acting tool's tip per frame: the manifest's
`tips` field (the synthetic benchmark records it); an event without it gets `unknown` verdicts.
"""

from __future__ import annotations

import argparse
import csv
import html
import logging
import os
from pathlib import Path

import numpy as np

from affordtissue.config import check_unchanged, device_of, load_params
from affordtissue.constants import PAIR_NAMES
from affordtissue.evaluation import html as page_html
from affordtissue.evaluation import report as md_report
from affordtissue.evaluation.figures import encode_png
from affordtissue.io.atomic import write_text

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--metrics", default="metrics")
    p.add_argument("--figures", default="reports/figures")
    p.add_argument("--results", default="reports/results.md")
    p.add_argument("--ablations", default="reports/ablations.md")
    p.add_argument("--chart", default="reports/ablations.csv", help="per-variant PCK@0.1 for `dvc plots`")
    p.add_argument("--html", default=None, help="also write the self-contained page here (reports/index.html)")
    p.add_argument("--checkpoint", default="models/full/model.safetensors", help="the model the strips run")
    p.add_argument("--manifest", default="data/imported/manifest.csv", help="the import stage's manifest: the events' videos and tips")
    p.add_argument("--frames", default="metrics/full_frames.csv",
                   help="evaluate's per-frame results: the test events and the main model's event intervals")
    p.add_argument("--strip-events", type=int, default=4, help="events shown as strips (0: none)")
    p.add_argument("--strip-frames", type=int, default=6, help="frames per strip")


def pick_events(frames_csv, n: int) -> list[str]:
    """Up to n event ids of evaluate's per-frame CSV: one per pair (in PAIR_NAMES order) first,
    then further events of each pair in turn."""
    by_pair: dict[str, list[str]] = {}
    with open(frames_csv, newline="") as f:
        for row in csv.DictReader(f):
            ids = by_pair.setdefault(row["pair"], [])
            if row["event_id"] not in ids:
                ids.append(row["event_id"])
    order = [p for p in PAIR_NAMES if p in by_pair] + sorted(p for p in by_pair if p not in PAIR_NAMES)
    out, k = [], 0
    while len(out) < n and any(k < len(by_pair[p]) for p in order):
        out += [by_pair[p][k] for p in order if k < len(by_pair[p])][:n - len(out)]
        k += 1
    return out


def read_frames(path) -> list[dict]:
    """The rows of a per-frame CSV (evaluate's, baselines'), the report's INTERVAL_METRICS as floats."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for line, r in enumerate(rows, start=2):
        for k in ("sample_id", "event_id", *md_report.INTERVAL_METRICS):
            if r.get(k) in (None, ""):
                raise ValueError(f"{path}: line {line}: field {k!r} is missing")
        for k in md_report.INTERVAL_METRICS:
            try:
                r[k] = float(r[k])
            except ValueError:
                raise ValueError(f"{path}: line {line}: field {k!r} = {r[k]!r}: not a number") from None
    return rows


def load_frames(frames_csv, baselines_csv) -> dict:
    """{"main": evaluate's per-frame records, and per prior of the baselines CSV (its `baseline`
    column) its records in the main model's frame order}; a file that is not there is left out."""
    if not Path(frames_csv).exists():
        return {}
    out = {"main": read_frames(frames_csv)}
    if Path(baselines_csv).exists():
        by_prior: dict[str, list[dict]] = {}
        for line, r in enumerate(read_frames(baselines_csv), start=2):
            if not r.get("baseline"):
                raise ValueError(f"{baselines_csv}: line {line}: field 'baseline' is missing")
            by_prior.setdefault(r["baseline"], []).append(r)
        for name, recs in by_prior.items():
            out[name] = md_report.align_frames(out["main"], recs, str(frames_csv), f"{baselines_csv} ({name})")
    return out


def build_strips(params, args) -> tuple[list, str]:
    """The event strips (evaluation.html.Strip) and a note on how they were made."""
    from affordtissue.data.manifest import load_manifest, load_tips
    from affordtissue.inference.predictor import AffordancePredictor
    from affordtissue.inference.strips import event_strip

    if args.strip_events < 1:
        return [], "No strips asked for (--strip-events 0)."
    if not Path(args.frames).exists():
        return [], f"No strips: {args.frames} (evaluate's per-frame results) not found."
    data = params.data
    events = {e.event_id: e for e in load_manifest(args.manifest, root=data.root, own_files=True)}
    chosen = [e for e in pick_events(args.frames, args.strip_events) if e in events]
    tips = {eid: t for eid, t in ((eid, load_tips(events[eid])) for eid in chosen) if t is not None}
    predictor = AffordancePredictor.from_checkpoint(args.checkpoint, device_of(params))
    strips = []
    for eid in chosen:
        ev = events[eid]
        frames = event_strip(predictor, ev, args.strip_frames, tips.get(eid))
        s = page_html.Strip(f"{eid}: {ev.tool} / {ev.action} (split {ev.split or '?'}, onset frame "
                            f"{ev.onset_frame}, {ev.fps:g} fps)",
                            note="" if eid in tips else "No tool tip is known for this event: the monitor says unknown.")
        for f in frames:
            st = f.state
            s.cells.append(page_html.StripCell(encode_png(f.image, f"{eid} frame {f.frame}"), f.frame,
                                               f.s_before_onset, st.status, st.distance_px, st.stop, st.reason, f.peak))
        strips.append(s)
        log.info("strip %s: %d frames", eid, len(frames))
    rule = predictor.region
    note = (f"Frames before the onset of {len(strips)} test events, each on a frame where the safety monitor "
            f"made a new prediction (streamed from the video's first frame). Colour: the predicted heatmap, colour "
            f"and opacity relative to the map's own peak (the peak probability is under each frame); magenta: the "
            f"predicted region ({'>= %g x peak' % rule.threshold if rule.relative else '>= %g' % rule.threshold}); "
            f"green: the annotated region; dot: the acting tool's tip, coloured by the monitor's verdict "
            f"(green inside, amber outside, grey unknown); a red frame: the monitor's stop.")
    return strips, note


PAGE_IMAGE_WIDTH = 1600  # px: wider PNGs (the contact sheet) are downscaled for the page


def page_png(png: bytes, max_width: int = PAGE_IMAGE_WIDTH) -> bytes:
    """PNG bytes no wider than max_width (INTER_AREA downscale; narrower images unchanged)."""
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    if img is None or img.shape[1] <= max_width:
        return png
    h = round(img.shape[0] * max_width / img.shape[1])
    ok, buf = cv2.imencode(".png", cv2.resize(img, (max_width, h), interpolation=cv2.INTER_AREA),
                           [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return buf.tobytes() if ok else png


def image_resolver(base: Path):
    """image(src) for evaluation.html.markdown_html: the data URI of a PNG relative to `base`
    (at most PAGE_IMAGE_WIDTH px wide)."""
    def image(src: str) -> str | None:
        p = base / src
        if p.suffix.lower() != ".png" or not p.is_file():
            return None
        return page_html.data_uri(page_png(p.read_bytes()))
    return image


def _body(md: str) -> str:
    """The Markdown without its first '# ' heading (the page's section heading replaces it)."""
    lines = md.splitlines()
    if lines and lines[0].startswith("# "):
        lines = lines[1:]
    return "\n".join(lines)


def html_page(docs: dict, strips: list, note: str, base: Path, title: str = "AffordTissue report") -> str:
    image = image_resolver(base)
    strip_body = f'<p class="note">{html.escape(note)}</p>' + "".join(page_html.strip_html(s) for s in strips)
    sections = [("results", "Results", page_html.markdown_html(_body(docs["results"]), image)),
                ("strips", "Test events before onset", strip_body),
                ("ablations", "Ablations", page_html.markdown_html(_body(docs["ablations"]), image))]
    return page_html.page(title, "reports/results.md and reports/ablations.md of this run, with the model's "
                                 "predictions and the safety monitor on test events", sections)


def run(args) -> int:
    docs = write_reports(args)
    if args.html:
        params = load_params(args.params)
        strips, note = build_strips(params, args)
        check_unchanged(params, "page")
        # Image references in the Markdown are relative to results.md's folder.
        write_text(args.html, html_page(docs, strips, note, Path(args.results).parent))
        log.info("wrote %s (%d strips)", args.html, len(strips))
    return 0


def write_reports(args) -> dict:
    """Write the Markdown reports and the ablation chart; returns {"results": md, "ablations": md}."""
    params = load_params(args.params)
    m = Path(args.metrics)
    full = md_report.read_metrics(m / "full.json")
    if full is None:
        raise FileNotFoundError(f"{m / 'full.json'} not found: run the evaluate stage first")
    names = list(params.ablations.variants)
    # The per-seed documents (ablate --runs-out); the metrics files hold their mean and sd only.
    ablations = {v: d for v in names if (d := md_report.read_metrics(m / "ablation_runs" / f"{v}.json")) is not None}
    externals = {p.stem: md_report.read_metrics(p) for p in sorted((m / "external").glob("*.json"))}
    externals = {k: next(iter(v.values())) if len(v) == 1 and "overall" not in v else v for k, v in externals.items()}
    figures = os.path.relpath(args.figures, Path(args.results).parent)
    frames = load_frames(args.frames, m / "baselines_frames.csv")
    docs = {"results": md_report.results_md(full, md_report.read_metrics(m / "baselines.json"), ablations, externals,
                                            figures, frames),
            "ablations": md_report.ablations_md(ablations)}
    check_unchanged(params, "reports")
    write_text(args.results, docs["results"])
    write_text(args.ablations, docs["ablations"])
    write_text(args.chart, md_report.ablation_chart(ablations))
    return docs
