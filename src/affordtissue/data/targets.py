"""Keypoints -> polygon -> Gaussian heatmap at the centroid, and the polygon mask (docs/design.md 3)."""

from __future__ import annotations

import cv2
import numpy as np


def polygon_centroid(poly) -> np.ndarray:
    """Area centroid (x, y) of a simple polygon (N, 2); the vertex mean when it is degenerate."""
    p = np.asarray(poly, dtype=np.float64)
    x, y = p[:, 0], p[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2.0
    if abs(area) < 1e-6:
        return p.mean(axis=0)
    cx = ((x + xn) * cross).sum() / (6.0 * area)
    cy = ((y + yn) * cross).sum() / (6.0 * area)
    return np.array([cx, cy])


def polygon_sigma(poly, sigma_scale: float, sigma_min_px: float) -> float:
    """Gaussian sigma from the polygon's size: scale * RMS corner distance to the centroid."""
    p = np.asarray(poly, dtype=np.float64)
    c = polygon_centroid(p)
    radius = float(np.sqrt(((p - c) ** 2).sum(axis=1).mean()))
    return max(sigma_scale * radius, sigma_min_px)


def gaussian_heatmap(center, sigma: float, height: int, width: int) -> np.ndarray:
    """(H, W) float32 Gaussian with peak 1 at `center` (x, y) in pixel-centre coordinates."""
    xs = np.arange(width, dtype=np.float32) + 0.5
    ys = np.arange(height, dtype=np.float32) + 0.5
    gx = np.exp(-((xs - center[0]) ** 2) / (2 * sigma**2))
    gy = np.exp(-((ys - center[1]) ** 2) / (2 * sigma**2))
    return (gy[:, None] * gx[None, :]).astype(np.float32)


def polygon_heatmap(poly, height: int, width: int, sigma_scale: float, sigma_min_px: float) -> np.ndarray:
    """The target heatmap of a keypoint polygon in a (height, width) frame."""
    return gaussian_heatmap(polygon_centroid(poly), polygon_sigma(poly, sigma_scale, sigma_min_px), height, width)


def polygon_mask(poly, height: int, width: int) -> np.ndarray:
    """(H, W) bool mask of the polygon, rasterised with 1/16 px vertex precision."""
    mask = np.zeros((height, width), np.uint8)
    # Vertices are continuous coordinates; pixel centres sit at +0.5 (cv2 takes integer centres).
    pts = np.round((np.asarray(poly, np.float64) - 0.5) * 16).astype(np.int32)
    cv2.fillPoly(mask, [pts], 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def resize_heatmap(heatmap: np.ndarray, height: int, width: int) -> np.ndarray:
    """Area-average (downsampling) or bilinear (upsampling) resize of an (H, W) map."""
    h, w = heatmap.shape
    interp = cv2.INTER_AREA if (height <= h and width <= w) else cv2.INTER_LINEAR
    return cv2.resize(heatmap.astype(np.float32), (width, height), interpolation=interp)


def _area_1d(values: np.ndarray, n: int) -> np.ndarray:
    """cv2.INTER_AREA (or bilinear when upsampling) of a 1-D profile to length n."""
    v = values.astype(np.float32)[None, :]
    interp = cv2.INTER_AREA if n <= v.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(v, (n, 1), interpolation=interp)[0]


def sample_targets(polygons, frame_sizes, size, sigma_scale: float, sigma_min_px: float):
    """Training targets of many samples: ((N, h, w) float32 heatmaps, (N,) sigmas, (N, 2) centroids).

    Each is the original-resolution Gaussian of `polygon_heatmap`, area-resized to `size`; the
    Gaussian is separable and so is the area filter, so the two 1-D profiles are resized and
    multiplied (the same values as resizing the full map, without building it).
    """
    h, w = size
    polygons = np.asarray(polygons, np.float64)
    heat = np.zeros((len(polygons), h, w), np.float32)
    sigmas = np.zeros(len(polygons), np.float32)
    cents = np.zeros((len(polygons), 2), np.float32)
    for i, (poly, (H, W)) in enumerate(zip(polygons, np.asarray(frame_sizes))):
        c = polygon_centroid(poly)
        s = polygon_sigma(poly, sigma_scale, sigma_min_px)
        gx = np.exp(-((np.arange(W) + 0.5 - c[0]) ** 2) / (2 * s**2))
        gy = np.exp(-((np.arange(H) + 0.5 - c[1]) ** 2) / (2 * s**2))
        heat[i] = np.outer(_area_1d(gy, h), _area_1d(gx, w))
        sigmas[i], cents[i] = s, c
    return heat, sigmas, cents
