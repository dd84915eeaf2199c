"""Overlays and the Fig. 2-style grid (rows = tool-action pairs, columns = times before onset).

cv2 and numpy only (matplotlib is not a dependency). Images are RGB uint8 throughout; only the
PNG encoder sees BGR.
"""

from __future__ import annotations

import cv2
import numpy as np

from affordtissue.data.regions import RegionRule
from affordtissue.data.targets import resize_heatmap
from affordtissue.io.atomic import write_bytes

GT_COLOR = (40, 220, 40)        # ground truth: polygon outline and target-region contour
PRED_COLOR = (255, 40, 255)     # prediction-region contour (magenta stands apart from the colormap)
TEXT_COLOR = (255, 255, 255)
BG_COLOR = (24, 24, 24)
LEGEND = ("colour: predicted heatmap / its peak   magenta: predicted region ({rule})   "
          "green: annotated polygon, target >= {t:g}")
# Tint: colour and opacity follow the heatmap divided by its own peak, so a map whose peak
# probability is low still shows where it points; a peak at or below PEAK_FLOOR tints nothing.
PEAK_FLOOR = 1e-6
TARGET_RULE = "absolute"  # targets are Gaussians with peak 1: both rules give the same region


def _as_rgb(frame: np.ndarray) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.ndim == 2:
        frame = np.repeat(frame[:, :, None], 3, axis=2)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"frame must be (H, W, 3) or (H, W), got {frame.shape}")
    if frame.dtype != np.uint8:
        frame = np.clip(frame, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(frame)


def _fit(heatmap: np.ndarray, height: int, width: int) -> np.ndarray:
    heatmap = np.asarray(heatmap, np.float32)
    if heatmap.shape != (height, width):
        heatmap = resize_heatmap(heatmap, height, width)
    return np.clip(heatmap, 0.0, 1.0)


def _thickness(img: np.ndarray) -> int:
    return max(1, round(max(img.shape[:2]) / 200))


def describe(rule: RegionRule) -> str:
    return (f">= {rule.threshold:g} x peak" if rule.relative else f">= {rule.threshold:g}")


def draw_contour(img: np.ndarray, heatmap: np.ndarray, rule: RegionRule, color, thickness: int | None = None) -> np.ndarray:
    """Draw, in place, the outline of the heatmap's region under `rule` (heatmap at img's size)."""
    mask = rule.mask(heatmap).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(img, contours, -1, color, thickness or _thickness(img), lineType=cv2.LINE_AA)
    return img


def draw_polygon(img: np.ndarray, polygon, color=GT_COLOR, thickness: int | None = None) -> np.ndarray:
    """Draw, in place, a closed polygon given in continuous pixel coordinates (centres at +0.5)."""
    pts = np.round((np.asarray(polygon, np.float64) - 0.5) * 16).astype(np.int32)  # 4 fractional bits
    cv2.polylines(img, [pts], True, color, thickness or _thickness(img), lineType=cv2.LINE_AA, shift=4)
    return img


def tint_of(heatmap: np.ndarray) -> np.ndarray:
    """The heatmap divided by its own peak (values in [0, 1]; zeros when the peak is <= PEAK_FLOOR)."""
    hm = np.asarray(heatmap, np.float32)
    peak = float(hm.max()) if hm.size else 0.0
    return hm / peak if peak > PEAK_FLOOR else np.zeros_like(hm)


def overlay(frame: np.ndarray, heatmap: np.ndarray, rule: RegionRule, polygon=None,
            alpha: float = 0.6, polygon_color=GT_COLOR) -> np.ndarray:
    """(H, W, 3) uint8 RGB: frame with the heatmap blended in the JET colormap, colour and opacity
    (alpha at the peak) following the heatmap divided by its own peak (`tint_of`), the contour of
    its region under `rule` (on the probabilities, not the tint), and the polygon's outline when given.

    frame: (H, W, 3) uint8 RGB; heatmap: values in [0, 1], resized to the frame when it differs;
    polygon: (K, 2) (x, y) in the frame's pixels.
    """
    img = _as_rgb(frame)
    height, width = img.shape[:2]
    hm = _fit(heatmap, height, width)
    tint = tint_of(hm)
    colour = cv2.cvtColor(cv2.applyColorMap((tint * 255).round().astype(np.uint8), cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
    weight = (alpha * tint)[:, :, None]
    out = np.ascontiguousarray((img * (1.0 - weight) + colour * weight).round().astype(np.uint8))
    draw_contour(out, hm, rule, PRED_COLOR)
    if polygon is not None:
        draw_polygon(out, polygon, polygon_color)
    return out


def _put_text(img: np.ndarray, text: str, x: int, y_mid: int, max_width: int, height: int) -> None:
    font = cv2.FONT_HERSHEY_SIMPLEX
    scale = height / 30.0
    (tw, th), _ = cv2.getTextSize(text, font, scale, 1)
    if tw > max_width:
        scale *= max_width / tw
        (tw, th), _ = cv2.getTextSize(text, font, scale, 1)
    cv2.putText(img, text, (x, y_mid + th // 2), font, scale, TEXT_COLOR, 1, cv2.LINE_AA)


def caption(img: np.ndarray, text: str) -> np.ndarray:
    """Write, in place, one line of text on a dark band at the image's bottom-left corner."""
    height, width = img.shape[:2]
    band = max(10, round(height / 16))
    (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, band / 30.0, 1)
    x1 = min(width, tw + 8)
    img[height - band:, :x1] = (img[height - band:, :x1] * 0.35).astype(np.uint8)
    _put_text(img, text, 4, height - band // 2, width - 8, band)
    return img


def peak_caption(heatmap: np.ndarray) -> str:
    """The caption of an overlay: the tint is relative to this peak probability."""
    return f"tint = heatmap / peak {float(np.max(heatmap)):.3f}"


def _cell(frame, target, pred, polygon, title, cell_h: int, cell_w: int, title_h: int, rule: RegionRule) -> np.ndarray:
    img = _as_rgb(frame)
    height, width = img.shape[:2]
    s = min(cell_h / height, cell_w / width)
    h, w = max(1, round(height * s)), max(1, round(width * s))
    # Draw at the cell's resolution (so lines stay crisp), the polygon scaled with the frame.
    small = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    pred_s = _fit(_fit(pred, height, width), h, w)
    target_s = _fit(_fit(target, height, width), h, w)
    poly_s = None if polygon is None else np.asarray(polygon, np.float64) * [w / width, h / height]
    view = overlay(small, pred_s, rule, poly_s)
    draw_contour(view, target_s, RegionRule(rule.threshold, TARGET_RULE), GT_COLOR)
    out = np.full((title_h + cell_h, cell_w, 3), BG_COLOR, np.uint8)
    y0, x0 = title_h + (cell_h - h) // 2, (cell_w - w) // 2
    out[y0:y0 + h, x0:x0 + w] = view
    _put_text(out, str(title), 4, title_h // 2, cell_w - 8, title_h)
    return out


def figure_grid(rows, out_png, rule: RegionRule, cell_width: int = 320, pad: int = 4) -> np.ndarray:
    """Write (atomically) and return a grid image like the paper's Fig. 2.

    rows: per pair, a list of (frame_rgb (H, W, 3) uint8, target (H, W), pred (H, W),
    polygon (4, 2), title); cells keep their frame's aspect ratio inside a common cell.
    """
    rows = [list(r) for r in rows if len(r)]
    cell_w = int(cell_width)
    if rows:
        aspects = [np.asarray(c[0]).shape[0] / np.asarray(c[0]).shape[1] for r in rows for c in r]
        cell_h = max(1, round(cell_w * max(aspects)))
    else:
        cell_h = round(cell_w * 9 / 16)
    title_h = max(14, cell_w // 14)
    ncols = max((len(r) for r in rows), default=1)
    grid_w = ncols * cell_w + (ncols + 1) * pad
    legend_h = title_h + pad
    grid_h = legend_h + max(len(rows), 1) * (title_h + cell_h + pad) + pad
    grid = np.full((grid_h, grid_w, 3), BG_COLOR, np.uint8)
    _put_text(grid, LEGEND.format(rule=describe(rule), t=rule.threshold) if rows else "no samples to show", pad, pad + title_h // 2,
              grid_w - 2 * pad, title_h)
    for i, r in enumerate(rows):
        y = legend_h + pad + i * (title_h + cell_h + pad)
        for j, c in enumerate(r):
            if len(c) != 5:
                raise ValueError(f"figure row {i}, cell {j}: expected (frame, target, pred, polygon, title), got {len(c)} items")
            x = pad + j * (cell_w + pad)
            grid[y:y + title_h + cell_h, x:x + cell_w] = _cell(*c, cell_h, cell_w, title_h, rule)
    write_png(out_png, grid)
    return grid


def encode_png(rgb: np.ndarray, what: str = "image") -> bytes:
    """The PNG bytes of an RGB uint8 image."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(_as_rgb(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"PNG encoding failed for {what}")
    return buf.tobytes()


def write_png(path, rgb: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG atomically."""
    write_bytes(path, encode_png(rgb, str(path)))
