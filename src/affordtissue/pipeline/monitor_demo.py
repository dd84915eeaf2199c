"""`affordtissue monitor-demo`: the safety monitor on a synthetic clip whose tool heads for the wrong tissue
(`synth.monitor_demo`)."""

from __future__ import annotations

import argparse
import json

from affordtissue.inference.safety import (
    MonitorConfig,
)
from affordtissue.synth.monitor_demo import monitor_demo


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default="models/full/model.safetensors", help="trained decoder")
    p.add_argument("--params", default="params.yaml", help="params file (reads synth: frame size, fps, timing)")
    p.add_argument("--out", default="reports/monitor_demo", help="output folder")
    p.add_argument("--pair", default="dissect-hook", help="tool-action pair as action-tool")
    p.add_argument("--case", type=int, default=1000, help="synthetic case number (beyond the dataset's: unseen)")
    p.add_argument("--region", choices=("model", "truth", "both"), default="both",
                   help="the model's predicted region, the ground-truth target region, or both")
    p.add_argument("--threshold", type=float, help="region threshold (default: the checkpoint's region rule)")
    p.add_argument("--threshold-mode", choices=("relative", "absolute"),
                   help="default: the checkpoint's region rule")
    p.add_argument("--refresh-every", type=int, default=1, help="frames between predictions")
    p.add_argument("--trigger-frames", type=int, help="default: 0.12 s of frames (>= 2)")
    p.add_argument("--clear-frames", type=int, help="default: 0.2 s of frames (>= 2)")
    p.add_argument("--engage-px", type=float, help="default: 0.15 x the frame diagonal")
    p.add_argument("--device", default="auto")
    p.add_argument("--overwrite", action="store_true")


def run(args) -> int:
    from affordtissue.config import load_params, resolve_device

    synth_cfg = load_params(args.params).synth
    over = {k: v for k, v in {"threshold": args.threshold, "threshold_mode": args.threshold_mode,
                              "refresh_every": args.refresh_every, "trigger_frames": args.trigger_frames,
                              "clear_frames": args.clear_frames, "engage_px": args.engage_px}.items()
            if v is not None}
    regions = ("model", "truth") if args.region == "both" else (args.region,)
    summary = monitor_demo(args.checkpoint, synth_cfg, args.out, pair=args.pair, case=args.case, regions=regions,
                           config=MonitorConfig.for_fps(synth_cfg.fps, **over),
                           device=resolve_device(args.device), overwrite=args.overwrite)
    print(json.dumps(summary["results"], indent=1))
    return 0
