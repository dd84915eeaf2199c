"""The one metric definition of the project (docs/design.md 4), per frame at the frame's own resolution.

Per frame (pred and target are (H, W) maps in [0, 1]):

- `dice`: soft Dice 2 sum(p g) / (sum p + sum g) on the heatmaps themselves (no threshold).
- `pck@0.05`, `pck@0.1`: 1.0 when the predicted point, the pixel centre of argmax(pred), lies
  within a * max(H, W) of the target centroid (x, y), else 0.0.
- `hd`, `assd` (px): between the predicted region and the target region `target >= threshold`
  (the target is a Gaussian with peak 1, so at 0.5 its region is the disc of radius
  sigma * sqrt(2 ln 2) about the centroid). The predicted region is `pred >= threshold *
  max(pred)` with `relative=True` (the evaluate stage's default, `eval.threshold_mode:
  relative`: the heatmap normalised to peak 1 like the target and the priors, so a spatially
  unsure but well-placed prediction still has a region) or `pred >= threshold` with
  `relative=False` (absolute: a prediction whose probabilities stay below the threshold is
  empty).
  Boundaries are mask XOR binary erosion (3x3 cross), with everything outside the image counting
  as background, so region pixels on the image border are boundary pixels: this is what MONAI's
  `get_mask_edges` does (it crops the union's bounding box with a 1 px margin and zero-pads past
  the image, monai/metrics/utils.py), and scipy's erosion gives the same with `border_value=0`.
  Distances are exact Euclidean distance transforms (scipy `distance_transform_edt`) of one
  boundary read at the other's pixels. HD is the larger of the two directed Hausdorff distances;
  ASSD pools both directions' distances and takes one mean (MONAI's
  `compute_average_surface_distance(symmetric=True)`).
- An empty predicted region (or an empty target region) scores `hd = assd =` the image diagonal
  sqrt(H^2 + W^2); `empty` is 1.0 when the predicted region is empty, so it is counted.
- `hd_norm`, `assd_norm`: hd and assd divided by the image diagonal, so that results at
  different resolutions compare.

Saliency metrics (Bylinskii et al. 2019, "What do different evaluation metrics tell us about
saliency models?"; the MIT saliency benchmark's code; as the affordance-hotspot papers report
them), with P = pred / sum(pred) and Q = target / sum(target), in float64:

- `sim`: histogram intersection sum(min(P, Q)), in [0, 1], 1 for identical distributions.
- `kld`: KL(Q || P) = sum(Q * log(eps + Q / (P + eps))), eps = 2.2204e-16 (the
  MATLAB `eps` of the MIT benchmark's KLdiv.m); 0 for identical distributions, lower is better.
- `nss`: the prediction standardised over the frame, Z = (pred - mean(pred)) / std(pred)
  (population std, ddof=0), averaged over the target's "fixations". The targets are Gaussians,
  not fixations: the fixations are the target's half-maximum region `target >= 0.5 *
  max(target)` (for the project's peak-1 targets, the disc `target >= 0.5`).
- Only the maps' mass matters to `sim` and `kld` (scaling pred changes neither) and only its
  shape to `nss` (unchanged under pred -> a * pred + b, a > 0). No min-max rescaling is applied
  first (the MIT similarity.m rescales each map to [0, 1]; here pred is already a probability map).
- Degenerate maps have defined values: an all-zero prediction is P = 0 everywhere (no mass), so
  `sim` = 0 and `kld` = sum(Q * log(eps + Q / eps)), the largest value the formula gives for
  that target (log(1 / eps) = 36.0 minus Q's entropy: 25-30 for frame-sized Gaussians); a
  constant prediction (all-zero included) has `nss` = 0 (std 0); a constant non-zero
  prediction is the uniform P. An all-zero target (never a Gaussian target)
  is Q = 0: `sim` = `kld` = `nss` = 0. SIM and KLD refuse a map with negative values
  (ValueError); NSS takes any real map.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
from scipy import ndimage

from affordtissue.constants import PAIR_NAMES
from affordtissue.data.regions import RegionRule
from affordtissue.data.targets import gaussian_heatmap, polygon_centroid, resize_heatmap

log = logging.getLogger(__name__)

PCK_ALPHAS = (0.05, 0.1)
METRIC_KEYS = ("dice", "pck@0.05", "pck@0.1", "hd", "assd", "hd_norm", "assd_norm", "empty",
               "sim", "nss", "kld")
_EPS = 1e-12
KLD_EPS = 2.2204e-16  # MATLAB eps, as the MIT saliency benchmark's KLdiv.m
NSS_FIXATION_LEVEL = 0.5  # fixations: target >= 0.5 * max(target), the half-maximum region


def soft_dice(pred: np.ndarray, target: np.ndarray) -> float:
    """2 sum(p g) / (sum p + sum g); 0.0 when both maps are all zero (eps only avoids 0/0)."""
    # Products in (at least) float32, sums accumulated in float64: faster than float64 copies.
    pred, target = np.asarray(pred), np.asarray(target)
    pred = pred.astype(np.result_type(pred.dtype, np.float32), copy=False)
    target = target.astype(np.result_type(target.dtype, np.float32), copy=False)
    inter = np.multiply(pred, target).sum(dtype=np.float64)
    total = pred.sum(dtype=np.float64) + target.sum(dtype=np.float64)
    return float(2.0 * inter / max(total, _EPS))


def _flat64(m: np.ndarray) -> np.ndarray:
    return np.asarray(m, dtype=np.float64).ravel()


def _distributions(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat float64 maps normalised to sum 1; a map with no mass becomes all zeros."""
    out = []
    for name, m in (("pred", p), ("target", q)):
        if m.size and m.min() < 0:
            raise ValueError(f"{name} has {int((m < 0).sum())} negative values of {m.size}: "
                             "SIM and KLD need maps of mass >= 0")
        total = float(m.sum())
        out.append(m / total if total > 0 else np.zeros_like(m))
    return out[0], out[1]


def _sim(p: np.ndarray, q: np.ndarray) -> float:
    return float(np.minimum(p, q).sum())


def _kld(p: np.ndarray, q: np.ndarray, eps: float) -> float:
    on = q > 0  # pixels with Q = 0 add exactly 0 to the sum
    qs = q[on]
    # einsum, not BLAS dot: the same sum, without BLAS threads (10x slower on a busy machine).
    return float(np.einsum("i,i->", qs, np.log(eps + qs / (p[on] + eps)))) if qs.size else 0.0


def _nss(p: np.ndarray, q: np.ndarray, level: float) -> float:
    peak = float(q.max()) if q.size else 0.0
    if peak <= 0 or p.max() == p.min():  # no fixations, or a constant map (std 0)
        return 0.0
    mu = p.mean()
    z = p - mu
    std = math.sqrt(float(np.einsum("i,i->", z, z)) / z.size)  # population std (ddof=0)
    return float((p[q >= level * peak].mean() - mu) / std)


def saliency_scores(pred: np.ndarray, target: np.ndarray, eps: float = KLD_EPS,
                    level: float = NSS_FIXATION_LEVEL) -> dict:
    """{"sim", "nss", "kld"} of one frame (module doc), sharing the float64 copies of both maps."""
    pred, target = np.asarray(pred), np.asarray(target)
    if pred.shape != target.shape:
        raise ValueError(f"pred {pred.shape} and target {target.shape} must be the same shape")
    p, q = _flat64(pred), _flat64(target)
    nss_v = _nss(p, q, level)
    p, q = _distributions(p, q)
    return {"sim": _sim(p, q), "nss": nss_v, "kld": _kld(p, q, eps)}


def sim(pred: np.ndarray, target: np.ndarray) -> float:
    """Histogram intersection sum(min(P, Q)) of the sum-normalised maps; 0 when either has no mass."""
    return _sim(*_distributions(_flat64(pred), _flat64(target)))


def kld(pred: np.ndarray, target: np.ndarray, eps: float = KLD_EPS) -> float:
    """sum(Q log(eps + Q / (P + eps))), P = pred and Q = target normalised to sum 1 (P = 0 with no mass)."""
    return _kld(*_distributions(_flat64(pred), _flat64(target)), eps)


def nss(pred: np.ndarray, target: np.ndarray, level: float = NSS_FIXATION_LEVEL) -> float:
    """Mean of the standardised prediction over the fixations `target >= level * max(target)`.

    Any real-valued prediction; 0.0 for a constant one (std 0) and for an all-zero target.
    """
    return _nss(_flat64(pred), _flat64(target), level)


def argmax_point(heatmap: np.ndarray) -> np.ndarray:
    """(x, y) pixel centre of the heatmap's maximum (the first one in raster order on ties)."""
    i, j = np.unravel_index(int(np.argmax(heatmap)), heatmap.shape)
    return np.array([j + 0.5, i + 0.5])


def _boundary(mask: np.ndarray) -> np.ndarray:
    # border_value=0: outside the image is background, as MONAI's zero-padded crop (module doc).
    return mask ^ ndimage.binary_erosion(mask, border_value=0)


def boundary_distances(pred_region: np.ndarray, target_region: np.ndarray) -> tuple[float, float]:
    """(HD, ASSD) in px between two non-empty (H, W) bool regions' boundaries.

    Works on the union's bounding box plus a 1 px zero margin: both boundaries lie inside it, so
    the distance transforms there are exact and cost the box's size, not the frame's.
    """
    if pred_region.shape != target_region.shape:
        raise ValueError(f"region shapes differ: pred {pred_region.shape}, target {target_region.shape}")
    union = pred_region | target_region
    rows = np.flatnonzero(union.any(axis=1))
    cols = np.flatnonzero(union.any(axis=0))
    if rows.size == 0 or not pred_region.any() or not target_region.any():
        raise ValueError("boundary_distances needs two non-empty regions")
    box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
    p = np.pad(pred_region[box], 1)
    g = np.pad(target_region[box], 1)
    edge_p, edge_g = _boundary(p), _boundary(g)
    d_pg = ndimage.distance_transform_edt(~edge_g)[edge_p]  # pred boundary -> nearest target boundary
    d_gp = ndimage.distance_transform_edt(~edge_p)[edge_g]  # target boundary -> nearest pred boundary
    hd = max(float(d_pg.max()), float(d_gp.max()))
    assd = float((d_pg.sum() + d_gp.sum()) / (d_pg.size + d_gp.size))
    return hd, assd


def score_frame(pred: np.ndarray, target: np.ndarray, centroid, threshold: float = 0.5,
                relative: bool = False) -> dict:
    """Metrics of one frame (module doc): pred, target (H, W) in [0, 1]; centroid (x, y) px."""
    pred = np.asarray(pred)
    target = np.asarray(target)
    if pred.ndim != 2 or pred.shape != target.shape:
        raise ValueError(f"pred {pred.shape} and target {target.shape} must be the same (H, W)")
    for name, m in (("pred", pred), ("target", target)):
        if not np.isfinite(m).all():
            raise ValueError(f"{name} has {int((~np.isfinite(m)).sum())} non-finite values of {m.size}")
    height, width = pred.shape
    diag = math.hypot(height, width)
    out = {"dice": soft_dice(pred, target)}
    dist = float(np.hypot(*(argmax_point(pred) - np.asarray(centroid, np.float64))))
    for a in PCK_ALPHAS:
        out[f"pck@{a:g}"] = float(dist <= a * max(height, width))
    pred_region = RegionRule(threshold, "relative" if relative else "absolute").mask(pred)
    target_region = target >= threshold
    empty = not pred_region.any()
    if empty or not target_region.any():
        hd = assd = diag
    else:
        hd, assd = boundary_distances(pred_region, target_region)
    out.update(hd=hd, assd=assd, hd_norm=hd / diag, assd_norm=assd / diag, empty=float(empty))
    out.update(saliency_scores(pred, target))
    return out


def score_frames(
    preds_lowres: np.ndarray,
    polygons: np.ndarray | None,
    centroids: np.ndarray,
    sigmas: np.ndarray,
    frame_sizes: np.ndarray,
    threshold: float = 0.5,
    relative: bool = False,
    names=None,
) -> list[dict]:
    """Score N low-resolution predictions at their frames' resolution (the evaluate stage's path).

    preds_lowres: (N, h, w) probabilities at the decoder's output size, each resized to its
    frame's (H, W) by `targets.resize_heatmap` (bilinear when upsampling);
    polygons: (N, K, 2) target polygons or None, only checked against the centroids (a warning
    names rows whose centroid is more than 0.5 px from its polygon's: misaligned arrays);
    centroids: (N, 2) (x, y) and sigmas: (N,) in original-frame px define each target, the
    Gaussian `targets.gaussian_heatmap(centroid, sigma, H, W)` exactly as training builds it;
    frame_sizes: (N, 2) (H, W); names: (N,) sample ids an error names (else the row number).
    Returns one `score_frame` dict per row.
    """
    preds_lowres = np.asarray(preds_lowres)
    centroids = np.asarray(centroids, np.float64)
    sigmas = np.asarray(sigmas, np.float64)
    frame_sizes = np.asarray(frame_sizes)
    n = len(preds_lowres)
    if preds_lowres.ndim != 3:
        raise ValueError(f"preds_lowres must be (N, h, w), got {preds_lowres.shape}")
    for name, arr, shape in (("centroids", centroids, (n, 2)), ("sigmas", sigmas, (n,)), ("frame_sizes", frame_sizes, (n, 2))):
        if arr.shape != shape:
            raise ValueError(f"{name} must be {shape} for {n} predictions, got {arr.shape}")
    if polygons is not None:
        polygons = np.asarray(polygons, np.float64)
        if polygons.ndim != 3 or len(polygons) != n or polygons.shape[2] != 2:
            raise ValueError(f"polygons must be (N={n}, K, 2), got {polygons.shape}")
        off = [i for i in range(n) if np.hypot(*(polygon_centroid(polygons[i]) - centroids[i])) > 0.5]
        if off:
            log.warning("%d of %d centroids are > 0.5 px from their polygon's centroid (rows %s...)", len(off), n, off[:5])
    records = []
    for i in range(n):
        height, width = (int(v) for v in frame_sizes[i])
        pred = preds_lowres[i].astype(np.float32, copy=False)
        if pred.shape != (height, width):
            pred = resize_heatmap(pred, height, width)
        target = gaussian_heatmap(centroids[i], float(sigmas[i]), height, width)
        try:
            records.append(score_frame(pred, target, centroids[i], threshold, relative))
        except ValueError as e:  # name the frame (and its centroid and sigma: a NaN there is the usual cause)
            who = f"sample {names[i]}" if names is not None else f"row {i}"
            raise ValueError(f"{who}: {e} (centroid {centroids[i].tolist()}, sigma {float(sigmas[i]):g}, "
                             f"frame {height}x{width})") from None
    return records


def concurrent_rows(index) -> np.ndarray:
    """Per row of a sample index, whether it is a concurrent-action sample (target frame at or
    after the onset): training data, never scored and never a prior's."""
    return np.asarray(index.columns["t0"]) >= np.asarray(index.columns["onset"])


def pre_onset(index, rows) -> np.ndarray:
    """`rows` of a sample index less the concurrent-action samples (`concurrent_rows`)."""
    rows = np.asarray(rows, dtype=np.int64)
    return rows[~concurrent_rows(index)[rows]]


def _mean_block(recs: list[dict]) -> dict:
    block = {k: (round(float(np.mean([r[k] for r in recs])), 6) if recs else None) for k in METRIC_KEYS}
    block["n"] = len(recs)
    return block


def summarize(records: Sequence[dict], pairs: Sequence) -> dict:
    """Means over frames, overall and per tool-action pair.

    pairs: per record, a pair index into constants.PAIRS or a name from PAIR_NAMES. Returns
    {"overall": {metric: mean, ..., "n": N}, "per_pair": {"dissect-hook": {...}, ...}} with every
    pair listed (metrics None when it has no frames). The mean of `empty` is the fraction of
    frames with an empty predicted region. Floats are rounded to 6 decimals.
    """
    if len(records) != len(pairs):
        raise ValueError(f"{len(records)} records but {len(pairs)} pair labels")
    names = []
    for p in pairs:
        if isinstance(p, str):
            if p not in PAIR_NAMES:
                raise ValueError(f"unknown pair name {p!r}; valid: {', '.join(PAIR_NAMES)}")
            names.append(p)
        else:
            k = int(p)
            if not 0 <= k < len(PAIR_NAMES):
                raise ValueError(f"pair index {k} out of range 0..{len(PAIR_NAMES) - 1}")
            names.append(PAIR_NAMES[k])
    return {
        "overall": _mean_block(list(records)),
        "per_pair": {name: _mean_block([r for r, q in zip(records, names) if q == name]) for name in PAIR_NAMES},
    }
