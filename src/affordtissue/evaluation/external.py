"""Score an external model's predictions with the paper's protocol (Molmo / Qwen / SAM3).

Each external prediction (a polygon, a mask or a point in original-frame pixels) becomes a
Gaussian at its centroid, as the paper does, and goes through `metrics.score_frames` like the
model's heatmaps, with the region rule of `eval` (`affordtissue score-external`).
"""

from __future__ import annotations

import csv
import json
import logging
from pathlib import Path

import cv2
import numpy as np

from affordtissue.config import TargetConfig
from affordtissue.data.regions import RegionRule
from affordtissue.data.samples import SampleIndex
from affordtissue.data.targets import gaussian_heatmap, polygon_centroid, polygon_sigma
from affordtissue.evaluation.metrics import score_frames, summarize

log = logging.getLogger(__name__)

EXTERNAL_FIELDS = ("polygon", "mask", "point")


# ----------------------------------------------------------------------------- external models


class ExternalError(ValueError):
    """A predictions file row that cannot be scored; the message names file, row and field."""


def _given(value) -> bool:
    return value is not None and not (isinstance(value, str) and not value.strip())


def _points(value, field: str, n_min: int, n_max: int | None) -> np.ndarray:
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except json.JSONDecodeError as e:
            raise ExternalError(f"field {field!r}: not JSON ({e.msg}): {value[:60]!r}") from None
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ExternalError(f"field {field!r}: expected numbers, got {value!r}") from None
    if field == "point":
        if arr.shape != (2,):
            raise ExternalError(f"field 'point': expected [x, y], got shape {arr.shape}")
    elif arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < n_min:
        raise ExternalError(f"field {field!r}: expected [[x, y], ...] with >= {n_min} vertices, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ExternalError(f"field {field!r}: non-finite coordinates {value!r}")
    return arr


def _read_mask(value, frame_size, base_dir) -> np.ndarray:
    if isinstance(value, np.ndarray):
        mask = value
    else:
        path = Path(value)
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if mask is None:
            raise ExternalError(f"field 'mask': cannot read image {str(path)!r}")
    if mask.ndim == 3:
        mask = mask.any(axis=2)
    mask = mask != 0
    if mask.shape != tuple(frame_size):
        raise ExternalError(f"field 'mask': mask is {mask.shape[0]}x{mask.shape[1]} (HxW), "
                            f"the frame is {frame_size[0]}x{frame_size[1]}")
    return mask


def external_heatmap(row: dict, frame_size, targets_cfg: TargetConfig, base_dir=None,
                     point_sigma: float | None = None) -> np.ndarray:
    """(H, W) float32 Gaussian (peak 1) at the centroid of one external prediction.

    row: has exactly one of `polygon` ([[x, y], ...], original-frame px; JSON text accepted),
    `mask` (a PNG path, relative to base_dir, or an array; nonzero = region, at the frame's size)
    or `point` ([x, y]); absent fields may be missing, None or "". Sigma, as for the targets:
    polygon: targets.polygon_sigma (sigma_scale * RMS corner distance, floored at sigma_min_px);
    mask: the centroid of its pixel centres and sigma_scale * sqrt(area / pi) (the radius of the
    disc of equal area), floored; an empty mask is an empty prediction (all-zero heatmap);
    point: a point carries no extent, so it gets the narrowest target the pipeline makes,
    sigma_min_px (or `point_sigma`). Raises ExternalError naming the field.
    """
    height, width = (int(v) for v in frame_size)
    present = [f for f in EXTERNAL_FIELDS if _given(row.get(f))]
    if len(present) != 1:
        raise ExternalError(f"fields {list(EXTERNAL_FIELDS)}: need exactly one, got {present or 'none'}")
    field = present[0]
    if field == "polygon":
        poly = _points(row[field], field, 3, None)
        centre = polygon_centroid(poly)
        sigma = polygon_sigma(poly, targets_cfg.sigma_scale, targets_cfg.sigma_min_px)
    elif field == "mask":
        mask = _read_mask(row[field], (height, width), base_dir)
        ii, jj = np.nonzero(mask)
        if ii.size == 0:
            return np.zeros((height, width), np.float32)
        centre = np.array([jj.mean() + 0.5, ii.mean() + 0.5])
        sigma = max(targets_cfg.sigma_scale * float(np.sqrt(ii.size / np.pi)), targets_cfg.sigma_min_px)
    else:
        centre = _points(row[field], field, 1, 1)
        sigma = targets_cfg.sigma_min_px if point_sigma is None else float(point_sigma)
    return gaussian_heatmap(centre, sigma, height, width)


def read_predictions(path) -> list[tuple[int, dict]]:
    """(row number, row) of a JSONL (line numbers) or CSV (data-row numbers, header = 0) file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"predictions file not found: {path}")
    rows = []
    if path.suffix.lower() == ".csv":
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if reader.fieldnames is None or "sample_id" not in reader.fieldnames:
                raise ExternalError(f"{path}: CSV header must have a 'sample_id' column, got {reader.fieldnames}")
            for n, r in enumerate(reader, start=1):
                rows.append((n, {k: (v.strip() if isinstance(v, str) else v) for k, v in r.items()}))
    else:
        with open(path) as f:
            for n, line in enumerate(f, start=1):
                if not line.strip():
                    continue
                try:
                    r = json.loads(line)
                except json.JSONDecodeError as e:
                    raise ExternalError(f"{path}: row {n}: not JSON ({e.msg})") from None
                if not isinstance(r, dict):
                    raise ExternalError(f"{path}: row {n}: expected a JSON object, got {type(r).__name__}")
                rows.append((n, r))
    if not rows:
        raise ExternalError(f"{path}: no prediction rows")
    return rows


def external_predictions(path, index: SampleIndex, rows, targets_cfg: TargetConfig,
                         point_sigma: float | None = None) -> list[np.ndarray]:
    """Heatmaps, at each frame's size, of the predictions file's rows for index rows `rows`.

    Every row of the file must name a sample of the store and every scored sample needs exactly
    one row; rows for samples outside `rows` (other splits, say) are ignored and counted.
    """
    path = Path(path)
    by_id = {str(s): i for i, s in enumerate(index.columns["sample_id"])}
    wanted = {int(r): k for k, r in enumerate(rows)}
    found: dict[int, tuple[int, dict]] = {}
    ignored = 0
    for n, row in read_predictions(path):
        sid = row.get("sample_id")
        if not _given(sid):
            raise ExternalError(f"{path}: row {n}: field 'sample_id' is missing")
        sid = str(sid)
        if sid not in by_id:
            raise ExternalError(f"{path}: row {n}: field 'sample_id': unknown sample {sid!r} (not in {index.path})")
        i = by_id[sid]
        if i not in wanted:
            ignored += 1
            continue
        if i in found:
            raise ExternalError(f"{path}: row {n}: field 'sample_id': {sid!r} already given in row {found[i][0]}")
        found[i] = (n, row)
    missing = [str(index.columns["sample_id"][r]) for r in rows if int(r) not in found]
    if missing:
        raise ExternalError(f"{path}: no prediction for {len(missing)} of {len(rows)} scored samples, "
                            f"e.g. {missing[:5]}")
    if ignored:
        log.info("%s: ignored %d rows for samples outside the scored split", path, ignored)
    out = []
    for r in rows:
        n, row = found[int(r)]
        try:
            out.append(external_heatmap(row, index.frame_size[r], targets_cfg, base_dir=path.parent,
                                        point_sigma=point_sigma))
        except ExternalError as e:
            raise ExternalError(f"{path}: row {n} (sample {row['sample_id']!r}): {e}") from None
    return out


def score_external(path, index: SampleIndex, targets_cfg: TargetConfig, rule: RegionRule,
                   split: str = "test", point_sigma: float | None = None) -> dict:
    """Summary of an external model's predictions on a split's view-0 samples."""
    rows = index.select(split, views=False)
    if len(rows) == 0:
        raise ValueError(f"{index.path}: no {split} samples to score")
    maps = external_predictions(path, index, rows, targets_cfg, point_sigma)
    # score_frames takes an (N, h, w) stack; frames may differ in size, so score them one by one.
    records = []
    for r, m in zip(rows, maps):
        records += score_frames(m[None], index.polygons[r][None], index.centroids[r][None],
                                index.sigmas[r][None], index.frame_size[r][None], threshold=rule.threshold,
                                relative=rule.relative)
    return summarize(records, index.columns["pair"][rows])
