"""EfficientNet-Lite0 (the default encoder) against this machine's roofline, lever by lever.

Measures, in one run at the given thread count:
1. the roofline: the best GFLOP/s of a 2048 x 2048 fp32 torch.matmul, and memory bandwidth (GB/s
   of a 256 MB tensor copy, read + write);
2. frames/s of the stored stages ([2, 3] at 112 px, the default; [3, 4] at 224 px, the cholect50
   preset) through VideoEncoder.embed as the embed stage runs it (preprocess + forward), with the
   ImageNet weights, batches of `--batch` clips of 8 frames, for each lever:
   - `main`: timm's modules as built, contiguous NCHW (what the encoder did before);
   - `channels_last`: the frames and weights in channels-last layout;
   - `fold`: BatchNorm folded into the convolutions (`frame.fold_batchnorm`);
   - `fold+channels_last`: both (what LiteStages does now);
   - `compile` (with `--compile`): fold+channels_last under torch.compile, its compile time apart;
   and the GFLOP/s each reaches (FLOPs by torch.utils.flop_counter);
3. each lever's features against `main`'s as the store holds them (float16): the share of equal
   values, the largest difference, and the largest difference in float16 steps of the larger
   value (`frame.fp16_steps`: values below 1/1000 of the stage's largest count as that size).

    python benchmarks/bench_lite.py [--threads 2] [--batch 8] [--seconds 6] [--compile] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch

# benchmarks/ is the script's folder (sys.path[0])
from bench_encoders import matmul_gflops
from torch.utils.flop_counter import FlopCounterMode

from affordtissue.encoders import frame
from affordtissue.encoders.video import load_video_encoder

SIZES = {"112 px, stages [2, 3]": (112, [2, 3]), "224 px, stages [3, 4]": (224, [3, 4])}
LEVERS = {"main": (False, torch.contiguous_format), "channels_last": (False, torch.channels_last),
          "fold": (True, torch.contiguous_format), "fold+channels_last": (True, torch.channels_last)}


def copy_gbs(mb: int = 256, seconds: float = 2.0) -> float:
    src = torch.empty(mb * 2 ** 18)  # float32: 4 bytes each
    dst = torch.empty_like(src)
    dst.copy_(src)
    best, end = 0.0, time.perf_counter() + seconds
    while time.perf_counter() < end:
        t0 = time.perf_counter()
        dst.copy_(src)
        best = max(best, 2 * src.numel() * 4 / (time.perf_counter() - t0) / 1e9)
    return best


def encoder(stages, fold: bool, fmt, compiled: bool = False):
    enc = load_video_encoder("efficientnet_lite0", "imagenet", stages, amp="none")
    net, _, _ = frame.build_lite("efficientnet_lite0", "imagenet", 0)
    enc.backbone = frame.LiteStages(net, stages, fold=fold, memory_format=fmt).eval().requires_grad_(False)
    if compiled:
        enc.backbone = torch.compile(enc.backbone)
    return enc


def frames_per_s(enc, clips, seconds: float) -> tuple[float, float]:
    """(best, median) frames/s over repeated batches for at least `seconds` (after one warm-up)."""
    enc.embed(clips)
    rates, end = [], time.perf_counter() + seconds
    while time.perf_counter() < end or len(rates) < 3:
        t0 = time.perf_counter()
        enc.embed(clips)
        rates.append(clips.shape[0] * clips.shape[1] / (time.perf_counter() - t0))
    return max(rates), float(np.median(rates))


def compare(ref, out) -> dict:
    """Features as the store holds them (float16): the share of equal values, the largest
    difference, and the largest in float16 steps of the larger value (`frame.fp16_steps`)."""
    a = [f.numpy().astype(np.float16) for f in ref]
    b = [f.numpy().astype(np.float16) for f in out]
    return {"equal": float(np.mean(np.concatenate([(x == y).ravel() for x, y in zip(a, b)]))),
            "max_abs": max(float(np.max(np.abs(x.astype(np.float32) - y))) for x, y in zip(a, b)),
            "max_ulp": max(float(frame.fp16_steps(x, y).max()) for x, y in zip(a, b))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=8, help="clips per batch (params vision_encoder.batch_size)")
    ap.add_argument("--seconds", type=float, default=6.0, help="timed seconds per lever and size")
    ap.add_argument("--compile", action="store_true", help="also time fold+channels_last under torch.compile")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out = {"cpu": platform.processor() or platform.machine(), "capability": torch.backends.cpu.get_cpu_capability(),
           "threads": args.threads, "torch": torch.__version__,
           "matmul_gflops": round(matmul_gflops(torch.float32, 2048), 1), "copy_gbs": round(copy_gbs(), 1), "sizes": {}}
    print(f"CPU capability {out['capability']}, {args.threads} threads, torch {torch.__version__}")
    print(f"roofline: fp32 matmul {out['matmul_gflops']} GFLOP/s, copy {out['copy_gbs']} GB/s")
    levers = dict(LEVERS, **({"compile": (True, torch.channels_last)} if args.compile else {}))
    rng = np.random.default_rng(0)
    for label, (px, stages) in SIZES.items():
        clips = rng.integers(0, 256, (args.batch, 8, px, px, 3), dtype=np.uint8)
        flops_enc = encoder(stages, False, torch.contiguous_format)
        with FlopCounterMode(display=False) as fc, torch.inference_mode():
            flops_enc.embed(clips[:1])
        gflop_frame = fc.get_total_flops() / 8 / 1e9
        ref = flops_enc.embed(clips)
        rows = {}
        print(f"\n{label}: {gflop_frame:.3f} GFLOP a frame, batches of {args.batch} clips x 8 frames")
        print("| lever | frames/s best | median | x main | GFLOP/s | % of matmul | equal (fp16) | max diff | max ulp |")
        print("|---|---|---|---|---|---|---|---|---|")
        for name, (fold, fmt) in levers.items():
            t0 = time.perf_counter()
            enc = encoder(stages, fold, fmt, compiled=name == "compile")
            got = enc.embed(clips)  # the first call compiles
            setup = time.perf_counter() - t0
            best, med = frames_per_s(enc, clips, args.seconds)
            cmp = compare(ref, got)
            rows[name] = {"best": round(best, 1), "median": round(med, 1), "setup_s": round(setup, 1), **cmp}
            speed = med / rows["main"]["median"]
            print(f"| {name} | {best:.1f} | {med:.1f} | {speed:.2f} | {med * gflop_frame:.1f} | "
                  f"{100 * med * gflop_frame / out['matmul_gflops']:.0f}% | {cmp['equal']:.4f} | {cmp['max_abs']:.2g} | "
                  f"{cmp['max_ulp']:.1f} |" + (f" (setup + compile {setup:.0f} s)" if name == "compile" else ""))
        out["sizes"][label] = {"gflop_frame": gflop_frame, "levers": rows}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
