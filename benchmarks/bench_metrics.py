"""Per-frame cost of `metrics.score_frame` next to MONAI's HD + ASSD on the same masks, same run.

Frames at 240x426 (the synthetic benchmark) and 1080x1920 (full-HD laparoscopy). Targets are
Gaussians (sigma 4% of the frame's larger side) at random centroids; predictions are
upsampled 56x56 maps, like the decoder's: a Gaussian near the target plus a weaker second blob,
and in the `diffuse` case a wide one whose region covers much of the frame. MONAI gets the
thresholded masks as ready (1, 1, H, W) tensors and runs `compute_hausdorff_distance` and
`compute_average_surface_distance(symmetric=True)`; ours is the whole `score_frame` (Dice,
PCK, HD, ASSD) and, separately, its HD + ASSD part. Best of `--repeats`, ms per frame.

    python benchmarks/bench_metrics.py [--frames 20] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import torch
from monai.metrics import compute_average_surface_distance, compute_hausdorff_distance

from affordtissue.data.targets import gaussian_heatmap, resize_heatmap
from affordtissue.evaluation.metrics import boundary_distances, score_frame

SIZES = ((240, 426), (1080, 1920))


def make_frames(height: int, width: int, n: int, diffuse: bool, seed: int = 0):
    rng = np.random.default_rng(seed)
    out = []
    side = max(height, width)
    for _ in range(n):
        c = np.array([rng.uniform(0.15, 0.85) * width, rng.uniform(0.15, 0.85) * height])
        target = gaussian_heatmap(c, 0.04 * side, height, width)
        lo_c = (c + rng.normal(0, 0.05 * side, 2)) * [56 / width, 56 / height]
        lo = gaussian_heatmap(lo_c, (12.0 if diffuse else 3.0), 56, 56) * rng.uniform(0.7, 1.0)
        lo = np.maximum(lo, 0.6 * gaussian_heatmap(rng.uniform(5, 51, 2), 2.0, 56, 56))
        out.append((resize_heatmap(lo, height, width), target, c))
    return out


def best_ms(fn, frames, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        for f in frames:
            fn(*f)
        best = min(best, time.perf_counter() - t)
    return 1000 * best / len(frames)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    print(f"{'size':>10} {'case':>8} {'score_frame':>12} {'ours hd+assd':>13} {'monai hd+assd':>14} {'monai/ours':>11} {'max |diff| px':>14}")
    for height, width in SIZES:
        for diffuse in (False, True):
            frames = make_frames(height, width, args.frames, diffuse)
            masks = [(p >= 0.5, g >= 0.5) for p, g, _ in frames]
            tensors = [(torch.from_numpy(p[None, None].astype(np.float32)), torch.from_numpy(g[None, None].astype(np.float32)))
                       for p, g in masks]

            def monai(p, g):
                return (compute_hausdorff_distance(p, g, include_background=True).item(),
                        compute_average_surface_distance(p, g, include_background=True, symmetric=True).item())

            diff = max(max(abs(a - b) for a, b in zip(boundary_distances(*m), monai(*t))) for m, t in zip(masks, tensors))
            ours_full = best_ms(lambda p, g, c: score_frame(p, g, c), frames, args.repeats)
            ours = best_ms(boundary_distances, masks, args.repeats)
            ref = best_ms(monai, tensors, args.repeats)
            print(f"{height:>4}x{width:<5} {'diffuse' if diffuse else 'focused':>8} {ours_full:>9.2f} ms {ours:>10.2f} ms "
                  f"{ref:>11.2f} ms {ref / ours:>10.2f}x {diff:>14.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
