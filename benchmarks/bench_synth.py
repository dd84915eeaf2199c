"""Benchmark: render the default synthetic benchmark (params.yaml `synth`) into a temp folder.

Prints frames rendered per second (world textures, planning, drawing and mp4 encoding all
included), the dataset's size on disk and its number of events and frames.

    .venv/bin/python benchmarks/bench_synth.py [--params params.yaml] [--threads N]
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import cv2

from affordtissue.config import load_params, section
from affordtissue.synth import synthesize, timing


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    root = Path(__file__).resolve().parents[1]
    parser.add_argument("--params", default=str(root / "params.yaml"))
    parser.add_argument("--threads", type=int, default=1, help="OpenCV threads (1: the one-core figure)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    cv2.setNumThreads(args.threads)
    p = Path(args.params)
    cfg = section(load_params(p), "synth")
    n, first, onset = timing(cfg)
    with tempfile.TemporaryDirectory(prefix="bench_synth_") as tmp:
        t0, c0 = time.perf_counter(), time.process_time()
        events = synthesize(cfg, Path(tmp) / "synthetic")
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        size = sum(f.stat().st_size for f in (Path(tmp) / "synthetic").rglob("*") if f.is_file())
        videos = sum(f.stat().st_size for f in (Path(tmp) / "synthetic" / "videos").glob("*.mp4"))
    frames = len(events) * n
    print(f"synth config: {cfg.cases} cases x {cfg.events_per_case} events, {cfg.width}x{cfg.height} @ {cfg.fps} fps, "
          f"{n} frames per event (first {first}, onset {onset}); OpenCV threads {args.threads}")
    print(f"events: {len(events)}  frames: {frames}")
    print(f"wall: {dt:.1f} s  ->  {frames / dt:.0f} frames/s   (process CPU {cpu:.1f} s -> {frames / cpu:.0f} "
          f"frames per CPU-second; wall > CPU means the core was shared)")
    print(f"size on disk: {size / 2**20:.1f} MB (videos {videos / 2**20:.1f} MB)")


if __name__ == "__main__":
    main()
