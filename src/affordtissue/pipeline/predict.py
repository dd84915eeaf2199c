"""`affordtissue predict`: heatmaps, region polygons and an overlay for a video + tool + action
from a checkpoint (the API is `predictor.AffordancePredictor`; the outputs, `writers`)."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import Sequence

from affordtissue.config import expected_training
from affordtissue.constants import ACTIONS, TOOLS

MODES = ("relative", "absolute")  # data.regions.MODES; the modules that need torch load in run(), so --help is fast

log = logging.getLogger(__name__)


def positive_fps(text: str) -> float:
    """--fps: a finite frame rate above 0 (argparse type)."""
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: a frame rate is a finite number > 0")
    return value


def parse_times(frames: Sequence[int] | None, seconds: Sequence[float] | None,
                fps: float | None) -> list[int] | None:
    """Target frame indices from --frames and --seconds (None when neither: every frame)."""
    from affordtissue.inference.predictor import PredictError

    out: list[int] = list(frames or [])
    if seconds:
        if not fps:
            raise PredictError("--seconds needs the source's frame rate (a frame folder has none: pass --fps)")
        out += [int(round(s * fps)) for s in seconds]
    return sorted(set(out)) if out else None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="trained decoder (.safetensors from the train stage)")
    p.add_argument("--video", required=True, help="video file or folder of frames")
    p.add_argument("--tool", required=True, help=f"one of {', '.join(TOOLS)}")
    p.add_argument("--action", required=True, help=f"one of {', '.join(ACTIONS)}")
    p.add_argument("--frames", type=int, nargs="+", help="target frame indices (default: every frame)")
    p.add_argument("--seconds", type=float, nargs="+", help="target times in seconds")
    p.add_argument("--every", type=int, help="predict every N-th frame")
    p.add_argument("--fps", type=positive_fps, help="frame rate of a frame folder (for --seconds and the overlay video)")
    p.add_argument("--out", required=True, help="output folder (heatmaps, regions.json, overlay)")
    p.add_argument("--heatmap-format", choices=("npy", "h5"), default="npy",
                   help="heatmaps at the decoder's resolution: heatmaps.npy or heatmaps.h5 (gzip); "
                        "writers.read_heatmaps resizes them to the frame")
    p.add_argument("--overlay", choices=("mp4", "png", "none"), default="mp4",
                   help="the frames with the heatmap and region drawn: overlay.mp4 (at the predicted frames' "
                        "own rate), overlay/<frame>.png, or none (fastest)")
    p.add_argument("--threshold", type=float, default=None,
                   help="region threshold (default: the one the checkpoint's metrics were scored with)")
    p.add_argument("--threshold-mode", choices=MODES, default=None,
                   help="relative (x the heatmap's peak) or absolute (default: the checkpoint's)")
    p.add_argument("--params", help="a params.yaml the checkpoint must match (clip, encoders, prompt)")
    p.add_argument("--vision-weights", help="local path of the vision weights, when moved since training")
    p.add_argument("--siglip2-model", help="local folder of the SigLIP 2 text model, when moved")
    p.add_argument("--device", default="auto", help="auto (CUDA when present, else CPU) | cpu | cuda | cuda:N")
    p.add_argument("--batch-size", type=int, default=8, help="clips per encoder batch")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.add_argument("--missing-frames", choices=("error", "hold"), default=None,
                   help="gaps in a numbered frame folder: hold (the last earlier frame stands in) or error "
                        "(default: the checkpoint's decode.missing_frames)")


def run(args) -> int:
    from affordtissue.config import load_params, resolve_device
    from affordtissue.data.regions import RegionRule
    from affordtissue.inference.predictor import (
        AffordancePredictor,
        PredictError,
        check_pair,
    )
    from affordtissue.inference.writers import check_output, write_prediction
    from affordtissue.io.video import FrameSource, VideoReadError
    from affordtissue.model.checkpoint import data_warning, expectations, read_metadata

    # Cheap checks first: a bad pair, output or video fails before any encoder loads.
    check_pair(args.tool, args.action)
    if args.every is not None and args.every < 1:
        raise PredictError(f"--every must be >= 1, got {args.every}")
    if args.batch_size < 1:
        raise PredictError(f"--batch-size must be >= 1, got {args.batch_size}")
    out = check_output(args.out, args.overwrite)
    if not Path(args.video).exists():
        raise VideoReadError(f"{args.video}: video file or frame folder not found")
    # Gaps in frame folders are held or refused as the checkpoint's data were (or as asked).
    policy = args.missing_frames or ((read_metadata(args.checkpoint)[1].get("samples") or {}).get("decode") or {}).get(
        "missing_frames", "error")
    with FrameSource.open(args.video, missing_frames=policy) as src:
        fps = args.fps or src.fps or None
        times = parse_times(args.frames, args.seconds, fps)
        if times is not None and args.every:
            raise PredictError("--every cannot be combined with --frames/--seconds")
        expect = expectations(**expected_training(load_params(args.params))) if args.params else None
        predictor = AffordancePredictor.from_checkpoint(
            args.checkpoint, resolve_device(args.device), vision_weights=args.vision_weights,
            siglip2_model=args.siglip2_model, expect=expect)
        rule = RegionRule(args.threshold if args.threshold is not None else predictor.region.threshold,
                          args.threshold_mode or predictor.region.mode)
        context = predictor.describe_context(fps)
        print(context, file=sys.stderr)
        first = src.read([src.first_index])[src.first_index]
        warning = data_warning(predictor.meta, *first.shape[:2], fps)
        if warning:
            print(warning, file=sys.stderr)
        stream = predictor.predict_source(src, args.tool, args.action, times, args.batch_size,
                                          every=args.every or 1, fps=fps)
        meta = {"checkpoint": str(args.checkpoint), "video": str(args.video), "tool": args.tool,
                "action": args.action, "fps": fps,
                "clip": {"frames": predictor.clip.frames, "stride": predictor.clip.stride,
                         "size": list(predictor.clip.size), "context": predictor.clip.context,
                         "trained_fps": predictor.clip.fps}, "context_frames": context,
                "training_data": predictor.meta.get("training_data"), "data_warning": warning}
        t0 = time.perf_counter()
        doc = write_prediction(stream, out, rule, heatmap_format=args.heatmap_format,
                               overlay=args.overlay, fps=fps, meta=meta, overwrite=args.overwrite,
                               overlay_fps=fps / args.every if fps and args.every else None)
    n = len(doc["frames"])
    log.info("predicted %d frames in %.1f s -> %s (%d with a region, rule %s %g)", n, time.perf_counter() - t0,
             out, sum(r["polygon"] is not None for r in doc["frames"]), rule.mode, rule.threshold)
    return 0
