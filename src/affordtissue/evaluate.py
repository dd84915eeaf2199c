"""Score a trained decoder on the test split (8 pre-action frames per clip, biased early).

Writes a DVC metrics file (overall and per tool-action pair), per-frame results for `dvc plots`,
the test predictions, and a Fig. 2-style grid of ground truth and prediction per pair.
"""

from __future__ import annotations

import argparse
import csv
import io
import logging
import os
from pathlib import Path

import cv2
import numpy as np
import torch

from .atomic import write_json, write_text
from .config import load_params, resolve_device, section
from .constants import PAIR_NAMES
from .manifest import load_manifest
from .samples import read_clips
from .targets import gaussian_heatmap, resize_heatmap
from .train import CachedData, load_cached, load_checkpoint, predict_logits, store_path
from .video_io import FrameSource

log = logging.getLogger(__name__)

FRAME_COLUMNS = ("sample_id", "event_id", "pair", "t0", "onset", "s_before_onset")


def score_rows(probs: np.ndarray, data: CachedData, rows, threshold: float, fps: dict | None = None,
               relative: bool = False):
    """Per-frame metric records and their summary for predicted probabilities (n, h, w)."""
    from .metrics import score_frames, summarize

    idx = data.index
    records = score_frames(probs, idx.polygons[rows], idx.centroids[rows], idx.sigmas[rows],
                           idx.frame_size[rows], threshold=threshold, relative=relative)
    for r, row in zip(records, rows):
        ev = str(idx.columns["event_id"][row])
        t0, onset = int(idx.columns["t0"][row]), int(idx.columns["onset"][row])
        rate = (fps or {}).get(ev)
        r.update(sample_id=str(idx.columns["sample_id"][row]), event_id=ev,
                 pair=PAIR_NAMES[int(idx.columns["pair"][row])], t0=t0, onset=onset,
                 s_before_onset=round((onset - t0) / rate, 4) if rate else float(onset - t0))
    return records, summarize(records, [r["pair"] for r in records])


def evaluate_model(model, data: CachedData, device, threshold: float, batch_size: int = 64,
                   split: str = "test", fps: dict | None = None, relative: bool = False):
    """(summary, per-frame records, probabilities, rows) of a decoder on a split's view-0 samples."""
    rows = data.index.select(split, views=False)
    if len(rows) == 0:
        raise ValueError(f"{data.index.path}: no {split} samples to evaluate")
    probs = torch.sigmoid(predict_logits(model, data, rows, device, batch_size)).numpy()
    records, summary = score_rows(probs, data, rows, threshold, fps, relative)
    return summary, records, probs, rows


def write_frames_csv(path, records) -> None:
    """One row per scored frame (FRAME_COLUMNS, then the metrics), written atomically."""
    metric_keys = [k for k in records[0] if k not in FRAME_COLUMNS]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(FRAME_COLUMNS) + metric_keys, lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow({k: (round(v, 6) if isinstance(v, float) else v) for k, v in r.items()})
    write_text(path, buf.getvalue())


def figure_rows(records, probs, data: CachedData, rows, manifest: str | None, per_pair: int = 4):
    """Inputs of figures.figure_grid: per pair, one test clip at `per_pair` times before onset.

    Frames come from the manifest's videos; without a manifest, the encoder's view of the target
    frame (the clip's last frame) is upsampled to the frame size instead.
    """
    events = {e.event_id: e for e in load_manifest(manifest)} if manifest else {}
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
            with FrameSource.open(events[ev].video) as src:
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


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--samples", default="data/decoded/samples.h5")
    p.add_argument("--stores", default="data/embeddings")
    p.add_argument("--manifest", default=None, help="manifest, to show original frames in the figure")
    p.add_argument("--checkpoint", default="models/full/model.safetensors")
    p.add_argument("--out", default="metrics/full.json")
    p.add_argument("--frames-out", default="metrics/full_frames.csv")
    p.add_argument("--predictions", default="data/predictions/full.npz")
    p.add_argument("--figure", default="reports/figures/predictions.png")


def run(args) -> int:
    from .figures import figure_grid
    from .predict import check_expectations

    params = load_params(args.params)
    t_cfg, v_cfg, prompt = section(params, "text_encoder"), section(params, "vision_encoder"), section(params, "prompt")
    eval_cfg = section(params, "eval")
    device = resolve_device(params.get("device", "auto"))
    model, model_args, meta = load_checkpoint(args.checkpoint, device)
    vision = {"encoder": v_cfg.name, "context": v_cfg.context}
    # Refuse a checkpoint trained on other caches (the predictor's check, naming each mismatch).
    check_expectations(meta, {"vision_encoder.name": v_cfg.name, "vision_encoder.context": v_cfg.context,
                              "text_encoder.name": t_cfg.name, "prompt.drop": list(prompt.drop)})
    data = load_cached(args.samples, store_path(args.stores, "text", t_cfg.name),
                       store_path(args.stores, "video", v_cfg.name, v_cfg.context), prompt.drop,
                       vision=vision, text_encoder=t_cfg.name, targets=section(params, "targets"))
    fps = {e.event_id: e.fps for e in load_manifest(args.manifest)} if args.manifest else None
    summary, records, probs, rows = evaluate_model(model, data, device, eval_cfg.threshold,
                                                   eval_cfg.batch_size, split=eval_cfg.split, fps=fps,
                                                   relative=eval_cfg.relative)
    summary["model"] = {"decoder": model_args["decoder"], "best_epoch": meta.get("best_epoch"),
                        "text_encoder": meta["text_store"].get("encoder"),
                        "text_weights": meta["text_store"].get("weights"),
                        "vision_encoder": meta["video_store"].get("encoder"),
                        "vision_weights": meta["video_store"].get("weights")}
    write_json(args.out, summary)
    write_frames_csv(args.frames_out, records)
    Path(args.predictions).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(args.predictions).with_name(".pred.tmp.npz")
    np.savez_compressed(tmp, sample_id=data.index.columns["sample_id"][rows], probs=probs.astype(np.float16))
    os.replace(tmp, args.predictions)
    figure_grid(figure_rows(records, probs, data, rows, args.manifest), args.figure)
    o = summary["overall"]
    log.info("test: n=%d dice %.3f pck@0.05 %.3f pck@0.1 %.3f hd %.1f assd %.1f", o["n"], o["dice"],
             o["pck@0.05"], o["pck@0.1"], o["hd"], o["assd"])
    return 0
