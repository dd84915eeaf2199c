"""The one region rule: which pixels of a heatmap are the predicted affordance region.

A region is `heatmap >= threshold x max(heatmap)` (mode `relative`: the heatmap normalised to
peak 1 like the targets and the priors) or `heatmap >= threshold` (mode `absolute`: a heatmap
that never reaches it has no region). The evaluate stage scores HD/ASSD on this region
(`eval.threshold`, `eval.threshold_mode`), and a checkpoint records the rule it was trained and
scored with, so `affordtissue predict`, the figures and the safety monitor draw and act on the
same region the reported metrics scored (`RegionRule.from_config`, `RegionRule.from_meta`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MODES = ("relative", "absolute")


@dataclass(frozen=True)
class RegionRule:
    """threshold in (0, 1]; mode relative | absolute (module doc)."""

    threshold: float
    mode: str

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"region mode {self.mode!r}; choose one of {list(MODES)}")
        if not 0 < float(self.threshold) <= 1:
            raise ValueError(f"region threshold {self.threshold!r} must be in (0, 1]")

    @property
    def relative(self) -> bool:
        return self.mode == "relative"

    def level(self, heatmap: np.ndarray) -> float:
        """The heatmap value at and above which a pixel is in the region."""
        peak = float(np.max(heatmap)) if np.size(heatmap) else 0.0
        return self.threshold * peak if self.relative and peak > 0 else float(self.threshold)

    def mask(self, heatmap: np.ndarray) -> np.ndarray:
        """(H, W) bool region of a heatmap."""
        heatmap = np.asarray(heatmap)
        return heatmap >= self.level(heatmap)

    def as_dict(self) -> dict:
        return {"threshold": float(self.threshold), "threshold_mode": self.mode}

    @classmethod
    def from_config(cls, eval_cfg) -> "RegionRule":
        """The rule of params' `eval` section (a config.EvalConfig): what evaluate scores HD/ASSD on."""
        return cls(float(eval_cfg.threshold), str(eval_cfg.threshold_mode))

    @classmethod
    def from_meta(cls, meta: dict) -> "RegionRule":
        """The rule a checkpoint records (train.checkpoint_meta's `region`)."""
        r = meta.get("region")
        if not r:
            raise ValueError("checkpoint metadata has no region rule (threshold, threshold_mode); "
                             "retrain it with this version")
        return cls(float(r["threshold"]), str(r["threshold_mode"]))


def region_contours(heatmap: np.ndarray, rule: RegionRule) -> list[np.ndarray]:
    """Outer contours of the region, largest area first, as cv2 (K, 1, 2) int32 arrays in
    pixel-index coordinates (every boundary pixel, no approximation)."""
    mask = rule.mask(heatmap).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    # A one-pixel-wide region has zero contour area: its point count breaks the tie.
    return sorted(contours, key=lambda c: (cv2.contourArea(c), len(c)), reverse=True)


def contour_polygon(contour: np.ndarray, epsilon_frac: float = 0.005) -> np.ndarray:
    """A cv2 contour simplified by approxPolyDP (epsilon: a fraction of its perimeter, >= 0.5 px)
    as (K, 2) float32 (x, y) in continuous pixels (pixel centres at +0.5, as `targets`)."""
    eps = max(0.5, epsilon_frac * cv2.arcLength(contour, True))
    approx = cv2.approxPolyDP(contour, eps, True)
    return approx.reshape(-1, 2).astype(np.float32) + 0.5


def region_polygon(heatmap: np.ndarray, rule: RegionRule) -> np.ndarray | None:
    """The affordance region's largest contour as a (K, 2) polygon (x, y px, continuous
    coordinates), or None when the region is empty."""
    contours = region_contours(heatmap, rule)
    return contour_polygon(contours[0]) if contours else None


def region_record(heatmap: np.ndarray, rule: RegionRule) -> dict:
    """JSON-ready summary of one heatmap, one consistent record: the peak point and value, and
    the region component that holds the peak (its polygon, which contains the peak, and its area
    in px), with the whole region's area and component count beside it."""
    i, j = np.unravel_index(int(np.argmax(heatmap)), heatmap.shape)
    mask = rule.mask(heatmap).astype(np.uint8)
    n, labels = cv2.connectedComponents(mask, connectivity=8)
    polygon, area = None, 0
    if mask[i, j]:
        own = (labels == labels[i, j]).astype(np.uint8)
        area = int(own.sum())
        contours, _ = cv2.findContours(own, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        contour = max(contours, key=len)
        poly = contour_polygon(contour)
        peak = (float(j) + 0.5, float(i) + 0.5)
        if cv2.pointPolygonTest(poly.reshape(-1, 1, 2), peak, False) < 0:
            poly = contour.reshape(-1, 2).astype(np.float32) + 0.5  # the simplification cut the peak off
        polygon = [[round(float(x), 2), round(float(y), 2)] for x, y in poly]
    return {
        "polygon": polygon,
        "area_px": area,
        "region_area_px": int(mask.sum()),
        "components": int(n - 1),
        "peak": [float(j) + 0.5, float(i) + 0.5],
        "peak_prob": round(float(heatmap[i, j]), 6),
    }
