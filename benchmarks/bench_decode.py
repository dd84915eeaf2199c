"""Decode-stage throughput next to a plain sequential cv2 read of the same files.

Writes a few synthetic mp4 videos (426x240, 25 fps, textured moving content) and a manifest
laid out like the synthetic benchmark's (3 s pre-action ranges, events spread over each video,
all three splits), runs `decode_events` with params.yaml's decode-stage sections, and prints
frames per second for both paths over the same files and their ratio (target >= 0.8), and the
store's bytes per sample. Both decode every frame of every file (the decode stage decodes each video
on to its real end to check the manifest against it), so the ratio is one of wall times; the
decode stage's frames up to the last one a sample uses ("source frames", its log's count) are
printed beside it. Best of `--repeats`. `--clip F S H W` overrides clip.frames, clip.stride and
clip.px (the paper's clip: --clip 32 8 224 224).

    python benchmarks/bench_decode.py [--videos 4] [--frames 300] [--repeats 3] [--clip 32 8 224 224]
    python benchmarks/bench_decode.py --manifest data/synthetic/manifest.csv   # an existing manifest's videos
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import h5py
import numpy as np

from affordtissue.config import load_params, section
from affordtissue.data.manifest import Event, load_manifest, write_manifest
from affordtissue.io.video import preprocess_frames
from affordtissue.pipeline.decode import READS, decode_events


def write_video(path: Path, n: int, width: int, height: int, fps: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    # Smooth texture larger than the frame, panned per frame, plus mild noise: decodes like
    # real footage (neither a flat colour nor incompressible noise).
    coarse = rng.integers(0, 255, (height // 8 + 4, (width + 2 * n) // 8 + 4, 3), dtype=np.uint8)
    world = cv2.resize(coarse, (coarse.shape[1] * 8, coarse.shape[0] * 8), interpolation=cv2.INTER_CUBIC)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    for i in range(n):
        f = world[: height, 2 * i: 2 * i + width].copy()
        f = cv2.add(f, rng.integers(0, 12, f.shape, dtype=np.uint8))
        cv2.circle(f, (int(width / 2 + 80 * np.sin(i / 20)), height // 2), 18, (230, 230, 230), -1)
        w.write(f)
    w.release()


def make_data(root: Path, videos: int, frames: int, width=426, height=240, fps=25.0) -> Path:
    events, splits = [], ("train", "train", "val", "test")
    pre = int(3 * fps)
    for v in range(videos):
        path = root / f"case{v:02d}.mp4"
        write_video(path, frames, width, height, fps, seed=v)
        onsets = np.linspace(pre + 2 * fps, frames - 2, 3).astype(int)
        for e, onset in enumerate(onsets):
            kp = ((150.0, 90.0), (220.0, 95.0), (215.0, 150.0), (145.0, 140.0))
            events.append(Event(f"case{v:02d}-e{e}", f"case{v:02d}", "bench", str(path), fps, width, height,
                                "hook", "dissect", int(onset), int(onset) - pre, int(onset), kp,
                                split=splits[v % len(splits)]))
    write_manifest(events, root / "manifest.csv")
    return root / "manifest.csv"


def plain_read(paths) -> int:
    n = 0
    for p in paths:
        cap = cv2.VideoCapture(str(p))
        while True:
            ok, _ = cap.read()
            if not ok:
                break
            n += 1
        cap.release()
    return n


def decoded_frames(store: Path) -> int:
    """Frames the decode stage decoded: every real frame of every video (its `videos` record)."""
    with h5py.File(store) as f:
        return sum(v["frames"] + v["missing"] for v in json.loads(f.attrs["videos"]).values())


def resize_only(store: Path, paths, size) -> tuple[int, float]:
    """Seconds to area-resize, alone, as many frames as the store holds (each needed one, once)."""
    with h5py.File(store) as f:
        n_needed = int(f["frames"].shape[0])
    frame = np.asarray(cv2.cvtColor(cv2.VideoCapture(str(paths[0])).read()[1], cv2.COLOR_BGR2RGB))
    frames = [frame.copy() for _ in range(64)]  # distinct buffers, as fresh decoded frames are
    t = time.perf_counter()
    for k in range(n_needed):
        preprocess_frames(frames[k % 64][None], size)
    return n_needed, time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", type=int, default=4)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--params", default=str(Path(__file__).resolve().parents[1] / "params.yaml"))
    ap.add_argument("--clip", type=int, nargs=4, metavar=("FRAMES", "STRIDE", "H", "W"),
                    help="override clip.frames, clip.stride, clip.px")
    ap.add_argument("--manifest", help="decode this manifest's events and videos instead of generated ones")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    params = load_params(args.params)
    cfg = {name: section(params, name) for name in READS}
    if args.clip:
        f, s, h, w = args.clip
        cfg["clip"] = dataclasses.replace(cfg["clip"], frames=f, stride=s, px=(h, w))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        manifest = Path(args.manifest) if args.manifest else make_data(root, args.videos, args.frames)
        events = load_manifest(manifest)
        paths = sorted({e.video for e in events})
        plain, dec, plain_cpu, dec_cpu, rs = [], [], [], [], []
        for _ in range(args.repeats):
            t, c = time.perf_counter(), time.process_time()
            n_plain = plain_read(paths)
            plain.append(n_plain / (time.perf_counter() - t))
            plain_cpu.append(n_plain / (time.process_time() - c))
            t, c = time.perf_counter(), time.process_time()
            counts = decode_events(events, root / "samples.h5", manifest_path=manifest, **cfg)
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            n_dec = decoded_frames(root / "samples.h5")
            dec.append(n_dec / wall)
            dec_cpu.append(n_dec / cpu)
            rs.append(resize_only(root / "samples.h5", paths, tuple(cfg["clip"].px)))
        n_samples = sum(counts["samples"].values())
        store_bytes = (root / "samples.h5").stat().st_size
    what = (f"{args.manifest}: {len(paths)} videos" if args.manifest
            else f"{len(paths)} videos x {args.frames} frames (426x240, 25 fps, mp4v)")
    print(f"decode benchmark: {what}; "
          f"{n_samples} samples ({counts['views']} augmented), clip {cfg['clip'].frames}x{cfg['clip'].stride} "
          f"-> {tuple(cfg['clip'].px)}, best of {args.repeats}")
    print(f"  plain cv2 sequential read: {max(plain):8.0f} frames/s ({n_plain} frames); "
          f"{max(plain_cpu):8.0f} per CPU-second")
    print(f"  decode stage:              {max(dec):8.0f} frames/s ({n_dec} frames decoded, "
          f"{counts['source_frames']} up to the last one a sample uses); {max(dec_cpu):8.0f} per CPU-second")
    n_needed, t_resize = min(rs, key=lambda x: x[1])
    print(f"  of which the resize alone: {n_needed} needed frames x cv2.INTER_AREA = {t_resize:.3f} s "
          f"({n_needed / t_resize:.0f} frames/s)")
    print(f"  store: {store_bytes:,} bytes, {store_bytes / n_samples:,.0f} per sample")
    ratio = max(dec) / max(plain)
    print(f"  ratio decode / plain read: {ratio:.2f} wall, {max(dec_cpu) / max(plain_cpu):.2f} CPU "
          f"(target >= 0.8; {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
