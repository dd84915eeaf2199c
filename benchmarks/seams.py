"""How much the token grid shows in predicted heatmaps: the mean jump between neighbouring pixels
across a token boundary over the mean jump between neighbours inside a token.

    python benchmarks/seams.py data/predictions/full.npz [more.npz ...] --patch 8

1.0 means the boundaries are as smooth as the rest; a per-token unpatchify with independent
blocks gives more. Reads evaluate's test predictions (`probs`, (n, H, W), decoder resolution).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def seam_ratio(probs: np.ndarray, patch: int) -> tuple[float, float, float]:
    """(boundary jump, interior jump, their ratio) over rows and columns of (n, H, W) maps."""
    p = probs.astype(np.float64)
    jumps, at = [], []
    for axis in (1, 2):
        d = np.abs(np.diff(p, axis=axis))                      # jump between pixel j and j+1
        j = np.arange(d.shape[axis])
        jumps.append(d)
        at.append((j + 1) % patch == 0)                         # j+1 starts a new token
    boundary = np.mean([d.take(np.flatnonzero(m), axis=a).mean() for d, m, a in zip(jumps, at, (1, 2))])
    interior = np.mean([d.take(np.flatnonzero(~m), axis=a).mean() for d, m, a in zip(jumps, at, (1, 2))])
    return float(boundary), float(interior), float(boundary / interior) if interior else float("inf")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("predictions", nargs="+")
    ap.add_argument("--patch", type=int, required=True, help="model.patch the predictions were made with")
    args = ap.parse_args()
    print("| predictions | maps | boundary jump | interior jump | ratio |")
    print("|---|---|---|---|---|")
    for path in args.predictions:
        probs = np.load(path)["probs"]
        b, i, r = seam_ratio(probs, args.patch)
        print(f"| {path} | {len(probs)} | {b:.5f} | {i:.5f} | {r:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
