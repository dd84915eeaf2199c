"""Embedding throughput of the frozen vision encoders against this machine's matmul peak.

For swin3d_t, r3d_18 and efficientnet_lite0 (`--encoders`; seeded random init: the speed does not
depend on the weights), at the embedded default clip (8 x 112 x 112), 8 x 224 x 224 and the
paper's (32 x 224 x 224), in fp32 and bf16
autocast: clips/s through VideoEncoder.embed (preprocess + forward, as the embed stage runs it),
FLOPs per clip (torch.utils.flop_counter on meta tensors), r3d_18 in both memory layouts, and the fraction of a large
torch.matmul's GFLOP/s in the same dtype that the encoder reaches. Also the feature shape of
every stage, to choose which to store.

    python benchmarks/bench_encoders.py [--threads N] [--quick] [--encoders ...] [--json results.json]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from affordtissue.config import load_params, section
from affordtissue.constants import VISION_STAGES as STAGES
from affordtissue.encoders.video import load_video_encoder

# The memory layouts timed side by side per encoder (the first is the one the encoder uses).
LAYOUTS = {"r3d_18": ["channels_last_3d", "contiguous_format"]}
CLIPS = {"default 8x112x112": (8, 112, 112), "8x224x224": (8, 224, 224), "paper 32x224x224": (32, 224, 224)}


def matmul_gflops(dtype, n: int, seconds: float = 2.0) -> float:
    """Best GFLOP/s of an n x n @ n x n torch.matmul in `dtype`."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    torch.matmul(a, b)
    best, t_end = 0.0, time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        t0 = time.perf_counter()
        torch.matmul(a, b)
        best = max(best, 2 * n ** 3 / (time.perf_counter() - t0) / 1e9)
    return best


def flops_and_shapes(enc, frames: int, h: int, w: int):
    """(FLOPs per clip, [(C, h, w)] per stage) from one forward on meta tensors (no compute)."""
    meta = copy.deepcopy(enc.backbone).to("meta")
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        outs = meta(torch.empty(1, 3, frames, h, w, device="meta"))
    return counter.get_total_flops(), [tuple(o.shape[1:]) for o in outs]


def clips_per_s(enc, frames: int, h: int, w: int, batch: int, reps: int, min_s: float) -> tuple[float, float]:
    """(best, median) clips/s over `reps` timed batches (and at least `min_s` seconds).

    The best rep is the headline: the 2 cores here are shared, so slower reps measure the
    neighbours, not the encoder."""
    clips = np.random.default_rng(0).integers(0, 256, (batch, frames, h, w, 3), dtype=np.uint8)
    enc.embed(clips)  # warm-up (oneDNN primitive creation)
    times, t_start = [], time.perf_counter()
    while len(times) < reps or time.perf_counter() - t_start < min_s:
        t0 = time.perf_counter()
        enc.embed(clips)
        times.append(time.perf_counter() - t0)
    return batch / min(times), batch / float(np.median(times))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--quick", action="store_true", help="default clip only")
    p.add_argument("--encoders", nargs="+", default=["swin3d_t", "r3d_18", "efficientnet_lite0"], choices=sorted(STAGES))
    p.add_argument("--amp", nargs="+", default=["none", "bf16"], choices=["none", "bf16"],
                   help="autocast modes to time (bf16 is emulated, and slow, on a CPU without it)")
    p.add_argument("--json", help="also write the results here")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    vision = section(load_params(Path(__file__).resolve().parents[1] / "params.yaml"), "vision_encoder")
    stored, embed_batch = vision.stages, vision.batch_size  # the default clip runs at the embed stage's batch

    print(f"# encoder benchmark: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads")
    peak = {"fp32": matmul_gflops(torch.float32, 2048),
            "bf16": matmul_gflops(torch.bfloat16, 4096) if "bf16" in args.amp else float("nan")}
    print(f"matmul peak (start): fp32 {peak['fp32']:.0f} GFLOP/s (2048^3), bf16 {peak['bf16']:.0f} GFLOP/s (4096^3)\n")

    print("## feature shapes per stage (C, h, w)\n")
    print("| encoder | clip | " + " | ".join(f"stage {s}" for s in (1, 2, 3, 4)) + " | GFLOPs/clip all stages |")
    print("|---|---|---|---|---|---|---|")
    shapes = {}
    for name in args.encoders:
        enc = load_video_encoder(name, "none", STAGES[name], seed=0)
        for label, (t, h, w) in CLIPS.items():
            fl, sh = flops_and_shapes(enc, t, h, w)
            shapes[f"{name} {label}"] = {"stages": [list(s) for s in sh], "gflops_all_stages": fl / 1e9}
            print(f"| {name} | {label} | " + " | ".join(str(s) for s in sh) + f" | {fl / 1e9:.1f} |")

    print(f"\n## throughput (stored stages: {stored})\n")
    print("| encoder | stages | clip | amp | batch | GFLOPs/clip | clips/s best (median) | GFLOP/s | % of matmul peak |")
    print("|---|---|---|---|---|---|---|---|---|")
    rows = []
    for name in args.encoders:
        for label, (t, h, w) in CLIPS.items():
            if args.quick and not label.startswith("default"):
                continue
            paper = not label.startswith("default")
            for amp, layout in ((a, m) for a in args.amp for m in LAYOUTS.get(name, [None])):
                enc = load_video_encoder(name, "none", stored[name], seed=0, amp=amp)
                if layout is not None:
                    enc.backbone.set_memory_format(getattr(torch, layout))
                fl, _ = flops_and_shapes(enc, t, h, w)
                batch = 1 if paper else embed_batch
                cps, med = clips_per_s(enc, t, h, w, batch, reps=2 if paper else 5, min_s=0 if paper else 4.0)
                dt = "bf16" if amp == "bf16" else "fp32"
                rate = fl * cps / 1e9
                row = {"encoder": name, "stages": stored[name], "clip": label, "amp": amp, "layout": layout,
                       "batch": batch, "gflops_per_clip": fl / 1e9, "clips_per_s": cps, "clips_per_s_median": med,
                       "gflops_per_s": rate, "fraction_of_matmul_peak": rate / peak[dt]}
                rows.append(row)
                shown = f"{name} ({layout})" if layout else name
                print(f"| {shown} | {stored[name]} | {label} | {amp} | {batch} | {fl / 1e9:.2f} | {cps:.2f} ({med:.2f}) | "
                      f"{rate:.0f} | {100 * rate / peak[dt]:.0f}% |", flush=True)
    # The cores are shared: measure the peak again and keep the better one (fractions use it).
    again = {"fp32": matmul_gflops(torch.float32, 2048),
             "bf16": matmul_gflops(torch.bfloat16, 4096) if "bf16" in args.amp else float("nan")}
    peak = {k: max(v, again[k]) for k, v in peak.items()}
    print(f"\nmatmul peak (best of start and end): fp32 {peak['fp32']:.0f}, bf16 {peak['bf16']:.0f} GFLOP/s; "
          f"fractions against it:")
    for r in rows:
        dt = "bf16" if r["amp"] == "bf16" else "fp32"
        r["fraction_of_matmul_peak"] = r["gflops_per_s"] / peak[dt]
        print(f"- {r['encoder']}{' ' + r['layout'] if r['layout'] else ''} {r['clip']} {dt}: {100 * r['fraction_of_matmul_peak']:.0f}%")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"threads": torch.get_num_threads(), "matmul_gflops": peak, "shapes": shapes,
                       "throughput": rows}, f, indent=1)


if __name__ == "__main__":
    main()
