"""Vision-free baselines, scored exactly like the model (docs/design.md 1, 4), with the same
region rule (`eval.threshold`, `eval.threshold_mode`).

- `pair_prior`: per tool-action pair, the mean training target heatmap. It answers "how much
  does knowing the pair alone tell you where the tool will act".
- `centre_prior`: one Gaussian at the image centre with the mean training sigma.

External models (Molmo, Qwen, SAM3 in the paper) are scored by `external`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from affordtissue.constants import PAIR_NAMES
from affordtissue.data.regions import RegionRule
from affordtissue.data.samples import SampleIndex
from affordtissue.data.targets import resize_heatmap
from affordtissue.evaluation.metrics import pre_onset, score_frames, summarize

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- priors


def pair_prior(index: SampleIndex, train_rows, size) -> np.ndarray:
    """(6, h, w) float32: the mean training heatmap of each pair, each scaled to peak 1.

    train_rows: the rows to average (the caller passes the train split's view-0 rows, so
    augmented copies do not weight some clips twice). size: (h, w) of the output, the decoder's
    heatmap size; the store's heatmaps are resized when they differ.

    Peak 1 because a prior is scored as a heatmap, like the paper's Gaussian-at-centroid
    baselines: a mean of Gaussians at scattered centroids peaks far below the absolute region
    threshold (metrics module doc), so unscaled its region would always be empty and HD/ASSD would
    say nothing; scaled, the region is where the pair's targets concentrate. A pair with no
    training rows falls back to the mean over all pairs (with a warning).
    """
    h, w = (int(v) for v in size)
    rows = np.asarray(train_rows, dtype=np.int64)
    if rows.size == 0:
        raise ValueError(f"{index.path}: no training rows to build the pair prior from")
    maps = index.heatmaps[rows].astype(np.float64)  # (n, h0, w0)
    pairs = np.asarray(index.columns["pair"])[rows]
    overall = maps.mean(axis=0)
    out = np.empty((len(PAIR_NAMES), h, w), np.float32)
    for k, name in enumerate(PAIR_NAMES):
        mine = pairs == k
        if mine.any():
            mean = maps[mine].mean(axis=0)
        else:
            log.warning("pair prior: no training samples of %s; using the all-pairs mean", name)
            mean = overall
        mean = mean.astype(np.float32)
        if mean.shape != (h, w):
            mean = resize_heatmap(mean, h, w)
        peak = float(mean.max())
        out[k] = mean / peak if peak > 0 else mean
    return out


def centre_prior(h: int, w: int, sigma_frac, at=(0.5, 0.5)) -> np.ndarray:
    """(h, w) float32 Gaussian with peak 1 at the centre of an (h, w) map (or at `at`, (x, y) as
    fractions of the width and height).

    sigma_frac: sigma as a fraction of the frame, a float or (of_height, of_width). Per axis,
    because the (h, w) map is stretched to each frame's (H, W): sigma/H and sigma/W of the
    training frames make the prior round again at the frames' resolution.
    """
    fy, fx = (float(sigma_frac), float(sigma_frac)) if np.isscalar(sigma_frac) else (float(v) for v in sigma_frac)
    if fy <= 0 or fx <= 0:
        raise ValueError(f"sigma_frac must be positive, got {sigma_frac!r}")
    xs = np.arange(w, dtype=np.float64) + 0.5
    ys = np.arange(h, dtype=np.float64) + 0.5
    gx = np.exp(-((xs - float(at[0]) * w) ** 2) / (2 * (fx * w) ** 2))
    gy = np.exp(-((ys - float(at[1]) * h) ** 2) / (2 * (fy * h) ** 2))
    return (gy[:, None] * gx[None, :]).astype(np.float32)


def mean_sigma_frac(index: SampleIndex, rows) -> tuple[float, float]:
    """Mean training sigma relative to the frame's (height, width)."""
    rows = np.asarray(rows, dtype=np.int64)
    sig = index.sigmas[rows].astype(np.float64)
    hw = index.frame_size[rows].astype(np.float64)
    return float((sig / hw[:, 0]).mean()), float((sig / hw[:, 1]).mean())


def score_rows(index: SampleIndex, rows, preds, rule: RegionRule) -> tuple[dict, list[dict]]:
    """(summary, per-frame records with sample_id, event_id and pair) of predictions on `rows`."""
    ids = [str(s) for s in index.columns["sample_id"][rows]]
    records = score_frames(preds, index.polygons[rows], index.centroids[rows], index.sigmas[rows],
                           index.frame_size[rows], threshold=rule.threshold, relative=rule.relative, names=ids)
    pairs = index.columns["pair"][rows]
    frames = [{"sample_id": sid, "event_id": str(ev), "pair": PAIR_NAMES[int(p)], **r}
              for sid, ev, p, r in zip(ids, index.columns["event_id"][rows], pairs, records)]
    return summarize(records, pairs), frames


@dataclass(frozen=True)
class PriorMaps:
    """The priors of a split's view-0 pre-onset samples, built from the train split's."""

    test: np.ndarray                  # the rows they score, in evaluate's order
    pair: np.ndarray                  # (6, h, w): pair_prior
    centre: np.ndarray                # (h, w): centre_prior
    sigma_frac: tuple[float, float]   # mean_sigma_frac of the train rows


def prior_maps(index: SampleIndex, size, split: str = "test") -> PriorMaps:
    """The priors of `split` (`metrics.pre_onset`: concurrent-action samples neither build nor
    are scored by a prior)."""
    train = pre_onset(index, index.select("train", views=False))
    test = pre_onset(index, index.select(split, views=False))
    if len(train) == 0 or len(test) == 0:
        raise ValueError(f"{index.path}: baselines need train and {split} samples "
                         f"(view 0: {len(train)} train, {len(test)} {split})")
    h, w = (int(v) for v in size)
    frac = mean_sigma_frac(index, train)
    log.info("baselines: %d train / %d test view-0 samples; heatmaps %dx%d; centre sigma %.3f H, %.3f W",
             len(train), len(test), h, w, *frac)
    return PriorMaps(test, pair_prior(index, train, (h, w)), centre_prior(h, w, frac), frac)


def score_maps(index: SampleIndex, maps: PriorMaps, rule: RegionRule) -> tuple[dict, dict]:
    """({"pair_prior": summary, "centre_prior": summary}, {name: per-frame records}) of `maps`."""
    test = maps.test
    scored = {
        "pair_prior": score_rows(index, test, maps.pair[index.columns["pair"][test]], rule),
        "centre_prior": score_rows(index, test, np.broadcast_to(maps.centre, (len(test), *maps.centre.shape)), rule),
    }
    return {k: s for k, (s, _) in scored.items()}, {k: f for k, (_, f) in scored.items()}


def score_priors(index: SampleIndex, size, rule: RegionRule, split: str = "test") -> tuple[dict, dict]:
    """score_maps of prior_maps: both priors on a split's view-0 pre-onset samples (the frames
    evaluate scores, in its order), built from the train split's."""
    return score_maps(index, prior_maps(index, size, split), rule)
