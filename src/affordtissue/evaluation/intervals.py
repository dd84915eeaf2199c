"""Event-level uncertainty: bootstrap intervals that resample events, not frames.

The frames of one event (its target frames, each a sample) are strongly correlated: a model
that finds an event's region finds it on all four of its frames. A frame bootstrap then
understates the spread a new video would show; the unit of resampling is the event.

- `event_table(records, metric, seeds_records=None)`: per event, the sum of the metric over
  its frames and its frame count (with several seeds, each frame's value is the mean over seeds:
  the model's expected score on that frame).
- `bootstrap_mean(...)`: the frame-pooled mean (sum over drawn events / frames over drawn
  events, so it equals the plain mean over frames on the full set) and its percentile interval.
- `paired_bootstrap(a, b, ...)`: the difference of two scorers' means on the same events, each
  draw resampling the events once for both (a paired test), its interval and verdict.

Every draw uses `numpy.random.default_rng(seed)`: the same records give the same interval.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["BOOTSTRAP_DRAWS", "LEVEL", "event_table", "bootstrap_mean", "paired_bootstrap",
           "seed_mean_records", "interval_text"]

BOOTSTRAP_DRAWS = 2000   # resamples per interval: the percentile ends move by < 0.002 at n >= 25 events
LEVEL = 0.95


def seed_mean_records(per_seed: Mapping[str, Sequence[dict]], metric: str) -> list[dict]:
    """One record per frame, its `metric` the mean over seeds (the frames must agree by sample_id,
    in the same order: every seed scores the same frames)."""
    seeds = list(per_seed)
    if not seeds:
        raise ValueError("no seeds to average")
    first = list(per_seed[seeds[0]])
    for s in seeds[1:]:
        ids = [r.get("sample_id") for r in per_seed[s]]
        if ids != [r.get("sample_id") for r in first]:
            raise ValueError(f"seed {s} scored other frames than seed {seeds[0]}: cannot pair them")
    out = []
    for i, r in enumerate(first):
        vals = [float(per_seed[s][i][metric]) for s in seeds]
        out.append({"event_id": r["event_id"], "sample_id": r.get("sample_id"), metric: float(np.mean(vals))})
    return out


def event_table(records: Sequence[dict], metric: str) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(event ids in first-seen order, per-event sum of `metric`, per-event frame count)."""
    if not records:
        raise ValueError("no records: nothing to bootstrap")
    index: dict[str, int] = {}
    sums, counts = [], []
    for r in records:
        try:
            ev, v = r["event_id"], float(r[metric])
        except KeyError as e:
            raise ValueError(f"record {r.get('sample_id', r)!r} has no {e.args[0]!r} field") from None
        if not np.isfinite(v):
            raise ValueError(f"record {r.get('sample_id', ev)!r}: {metric} = {v}: not finite")
        k = index.setdefault(ev, len(index))
        if k == len(sums):
            sums.append(0.0)
            counts.append(0)
        sums[k] += v
        counts[k] += 1
    return list(index), np.asarray(sums), np.asarray(counts, np.float64)


def _draws(n_events: int, draws: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, n_events, size=(draws, n_events))


def _interval(stats: np.ndarray, level: float) -> tuple[float, float]:
    lo, hi = np.quantile(stats, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def bootstrap_mean(records: Sequence[dict], metric: str, draws: int = BOOTSTRAP_DRAWS, level: float = LEVEL,
                   seed: int = 0) -> dict:
    """{"mean", "lo", "hi", "events", "frames"}: the frame-pooled mean of `metric` and its
    `level` percentile interval over `draws` resamples of the events (with replacement)."""
    _, sums, counts = event_table(records, metric)
    idx = _draws(len(sums), draws, seed)
    stats = sums[idx].sum(1) / counts[idx].sum(1)
    lo, hi = _interval(stats, level)
    return {"mean": float(sums.sum() / counts.sum()), "lo": lo, "hi": hi,
            "events": int(len(sums)), "frames": int(counts.sum())}


def paired_bootstrap(a: Sequence[dict], b: Sequence[dict], metric: str, draws: int = BOOTSTRAP_DRAWS,
                     level: float = LEVEL, seed: int = 0) -> dict:
    """a's mean minus b's on the same frames, resampling events jointly.

    Returns {"diff", "lo", "hi", "events", "frames", "verdict"}: verdict "above" when the
    interval lies above 0, "below" when under it, "within" otherwise. `a` and `b` must score the
    same frames (by sample_id, or by order when there is none) of the same events.
    """
    if len(a) != len(b):
        raise ValueError(f"paired bootstrap: {len(a)} frames against {len(b)}")
    for ra, rb in zip(a, b):
        if ra["event_id"] != rb["event_id"] or ra.get("sample_id") != rb.get("sample_id"):
            raise ValueError(f"paired bootstrap: frame {ra.get('sample_id', ra['event_id'])!r} against "
                             f"{rb.get('sample_id', rb['event_id'])!r}: the scorers saw other frames")
    diff = [{"event_id": ra["event_id"], metric: float(ra[metric]) - float(rb[metric])} for ra, rb in zip(a, b)]
    out = bootstrap_mean(diff, metric, draws, level, seed)
    out["diff"] = out.pop("mean")
    out["verdict"] = "above" if out["lo"] > 0 else "below" if out["hi"] < 0 else "within"
    return out


def interval_text(block: Mapping, digits: int = 3) -> str:
    """'[lo, hi]' of a `bootstrap_mean` or `paired_bootstrap` block."""
    f = f"{{:.{digits}f}}"
    return f"[{f.format(block['lo'])}, {f.format(block['hi'])}]"
