"""Score a decoder on cached samples with the one metric definition (`metrics`): the evaluate
and ablate stages' shared path."""

from __future__ import annotations

import numpy as np
import torch

from affordtissue.constants import PAIR_NAMES
from affordtissue.data.cache import CachedData, StreamedData, predict_logits
from affordtissue.data.regions import RegionRule


def score_rows(probs: np.ndarray, data: CachedData | StreamedData, rows, rule: RegionRule, fps: dict | None = None):
    """Per-frame metric records and their summary for predicted probabilities (n, h, w)."""
    from affordtissue.evaluation.metrics import score_frames, summarize

    idx = data.index
    records = score_frames(probs, idx.polygons[rows], idx.centroids[rows], idx.sigmas[rows],
                           idx.frame_size[rows], threshold=rule.threshold, relative=rule.relative,
                           names=[str(s) for s in idx.columns["sample_id"][rows]])
    for r, row in zip(records, rows):
        ev = str(idx.columns["event_id"][row])
        t0, onset = int(idx.columns["t0"][row]), int(idx.columns["onset"][row])
        rate = (fps or {}).get(ev)
        r.update(sample_id=str(idx.columns["sample_id"][row]), event_id=ev,
                 pair=PAIR_NAMES[int(idx.columns["pair"][row])], t0=t0, onset=onset,
                 s_before_onset=round((onset - t0) / rate, 4) if rate else float(onset - t0))
    return records, summarize(records, [r["pair"] for r in records])


def evaluate_model(model, data: CachedData | StreamedData, device, rule: RegionRule, batch_size: int = 64,
                   split: str = "test", fps: dict | None = None):
    """(summary, per-frame records, probabilities, rows) of a decoder on a split's view-0 pre-onset
    samples (a concurrent-action sample, t0 at or after its onset, is training data, never scored)."""
    from affordtissue.evaluation.metrics import pre_onset

    rows = pre_onset(data.index, data.index.select(split, views=False))
    if len(rows) == 0:
        raise ValueError(f"{data.index.path}: no {split} samples to evaluate")
    probs = torch.sigmoid(predict_logits(model, data, rows, device, batch_size)).numpy()
    records, summary = score_rows(probs, data, rows, rule, fps)
    return summary, records, probs, rows
