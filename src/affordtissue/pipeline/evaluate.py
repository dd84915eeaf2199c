"""Score a trained decoder on the test split (8 pre-action frames per clip, biased early).

Writes a DVC metrics file (overall and per tool-action pair), the per-frame results, a binned
PCK-vs-time-before-onset curve for `dvc plots`, the test predictions, and a Fig. 2-style grid of
ground truth and prediction per pair (regions drawn with the rule the metrics scored).

It reads only the cached features: the safety monitor, which runs the encoders live, is scored
by the `monitor` stage (pipeline/monitor.py).
"""

from __future__ import annotations

import argparse
import logging
import math

import cv2
import numpy as np

from affordtissue.config import (
    cache_sections,
    check_unchanged,
    device_of,
    expected_training,
    load_params,
)
from affordtissue.constants import PAIR_NAMES, STORES_DIR
from affordtissue.data.cache import (
    CachedData,
    StreamedData,
    load_cache,
    recorded_stores,
)
from affordtissue.data.manifest import load_manifest
from affordtissue.data.regions import RegionRule
from affordtissue.data.samples import read_clips
from affordtissue.data.targets import gaussian_heatmap, resize_heatmap
from affordtissue.evaluation.scoring import evaluate_model
from affordtissue.io.atomic import replacing, write_json
from affordtissue.io.tables import write_csv
from affordtissue.io.video import FrameSource
from affordtissue.model.checkpoint import (
    check_expectations,
    check_trained_with,
    expectations,
    load_checkpoint,
)

log = logging.getLogger(__name__)

FRAME_COLUMNS = ("sample_id", "event_id", "pair", "t0", "onset", "s_before_onset")


def figure_rows(records, probs, data: CachedData | StreamedData, rows, events: dict, per_pair: int = 4,
                missing_frames: str = "error"):
    """Inputs of figures.figure_grid: per pair, one test clip at `per_pair` times before onset.

    Frames come from the manifest's videos; without a manifest, the encoder's view of the target
    frame (the clip's last frame) is upsampled to the frame size instead.
    """
    out = []
    for pair in PAIR_NAMES:
        mine = [i for i, r in enumerate(records) if r["pair"] == pair]
        if not mine:
            continue
        ev = records[mine[0]]["event_id"]
        chosen = sorted((i for i in mine if records[i]["event_id"] == ev), key=lambda i: records[i]["t0"])
        pick = [chosen[j] for j in np.linspace(0, len(chosen) - 1, min(per_pair, len(chosen))).round().astype(int)]
        frames = {}
        if ev in events:
            with FrameSource.open(events[ev].video, missing_frames=missing_frames) as src:
                frames = src.read(sorted({records[i]["t0"] for i in pick}))
        row_imgs = []
        for i in pick:
            r = rows[i]
            H, W = (int(v) for v in data.index.frame_size[r])
            frame = frames.get(records[i]["t0"])
            if frame is None:
                frame = cv2.resize(read_clips(data.index.path, int(r), int(r) + 1)[0, -1], (W, H),
                                   interpolation=cv2.INTER_LINEAR)
            gt = gaussian_heatmap(data.index.centroids[r], float(data.index.sigmas[r]), H, W)
            title = f"{pair} -{records[i]['s_before_onset']:.1f}s pck{int(records[i]['pck@0.1'])}"
            row_imgs.append((frame, gt, resize_heatmap(probs[i], H, W), data.index.polygons[r], title))
        out.append(row_imgs)
    return out


def pck_by_time(records, bin_s: float = 0.25) -> list[dict]:
    """PCK@0.05/0.1 over the frames in each `bin_s`-wide bin of time before onset (a curve for
    `dvc plots`: the per-frame hits are 0/1; fields pck_0_1 and pck_0_05, as DVC's Vega templates
    read '@' and '.' in a field name as syntax)."""
    bins: dict[float, list[dict]] = {}
    for r in records:
        bins.setdefault(round(math.floor(r["s_before_onset"] / bin_s) * bin_s + bin_s / 2, 4), []).append(r)
    return [{"s_before_onset": b, "pck_0_1": round(float(np.mean([r["pck@0.1"] for r in rs])), 6),
             "pck_0_05": round(float(np.mean([r["pck@0.05"] for r in rs])), 6), "n": len(rs)}
            for b, rs in sorted(bins.items())]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--samples", default="data/decoded/samples.h5")
    p.add_argument("--stores", default=STORES_DIR)
    p.add_argument("--manifest", default=None, help="the import stage's manifest, to show original frames in the figure")
    p.add_argument("--checkpoint", default="models/full/model.safetensors")
    p.add_argument("--out", default="metrics/full.json")
    p.add_argument("--frames-out", default="metrics/full_frames.csv")
    p.add_argument("--curve-out", default="metrics/pck_by_time.csv", help="binned PCK vs time before onset")
    p.add_argument("--predictions", default="data/predictions/full.npz")
    p.add_argument("--figure", default="reports/figures/predictions.png")


def run(args) -> int:
    from affordtissue.evaluation.figures import figure_grid

    params = load_params(args.params)
    eval_cfg = params.eval
    device = device_of(params)
    model, model_args, meta = load_checkpoint(args.checkpoint, device)
    # Refuse a checkpoint trained with other settings than params name (each differing key), then
    # one whose recorded stores differ from the stores on disk in any feature attribute.
    check_expectations(meta, expectations(**expected_training(params)))
    check_trained_with(meta, model_args, params.decoder, params.model, params.train)
    video, text = recorded_stores(meta)
    data = load_cache(args.samples, args.stores, **cache_sections(params), expect_video=video, expect_text=text)
    rule = RegionRule.from_config(eval_cfg)
    events = ({e.event_id: e for e in load_manifest(args.manifest, root=params.data.root,
                                                                    own_files=True)}
              if args.manifest else {})
    fps = {k: e.fps for k, e in events.items()} or None
    summary, records, probs, rows = evaluate_model(model, data, device, rule, eval_cfg.batch_size,
                                                   split=eval_cfg.split, fps=fps)
    summary["model"] = {"decoder": model_args["decoder"], "best_epoch": meta.get("best_epoch"),
                        "text_encoder": meta["text_store"].get("encoder"),
                        "text_weights": meta["text_store"].get("weights"),
                        "vision_encoder": meta["video_store"].get("encoder"),
                        "vision_weights": meta["video_store"].get("weights")}
    # Every input is read (the figure's video frames included) before any output is written; the
    # metrics files go last, so a failed run leaves the previous ones.
    curve = pck_by_time(records)
    missing = params.decode.missing_frames
    grid = figure_rows(records, probs, data, rows, events, missing_frames=missing)
    check_unchanged(params, "metrics, predictions and figure")
    figure_grid(grid, args.figure, rule)
    with replacing(args.predictions) as tmp:
        np.savez_compressed(tmp, sample_id=data.index.columns["sample_id"][rows], probs=probs.astype(np.float16))
    write_csv(args.curve_out, curve)
    write_csv(args.frames_out, records, list(FRAME_COLUMNS) + [k for k in records[0] if k not in FRAME_COLUMNS])
    write_json(args.out, summary)
    o = summary["overall"]
    log.info("%s: n=%d dice %.3f pck@0.05 %.3f pck@0.1 %.3f hd %.1f assd %.1f", eval_cfg.split, o["n"], o["dice"],
             o["pck@0.05"], o["pck@0.1"], o["hd"], o["assd"])
    return 0
