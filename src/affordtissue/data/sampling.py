"""Which frames a sample uses (docs/design.md 3, sampling): the rules shared by the decode stage
and the live predictor, kept here so both import one copy.

- `context_indices(t0, frames, stride, first)`: the context of target frame t0, `frames` frames
  `stride` apart ending at t0, start-padded with the first available frame `first`;
- `context_indices_at(t0, frames, stride, first, trained_fps, fps)`: the same context measured
  in time, for a video whose frame rate differs from the one the clip settings were made for
  (a clip of 8 frames at stride 6 of a 25 fps video spans 1.68 s at any frame rate);
- `train_target_frames` (seeded random draws) and `eval_target_frames` (deterministic,
  early-biased quantiles): the target frames t0 of an event's pre-action range;
- `event_rng(seed, purpose, event_id)`: the per-event generator of the training draws, so an
  event's draws do not depend on the other events of the manifest.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

__all__ = ["context_indices", "context_indices_at", "train_target_frames", "eval_target_frames",
           "event_rng"]


def context_indices(t0: int, frames: int, stride: int, first: int = 0) -> list[int]:
    """[t0 - (frames-1)*stride, ..., t0 - stride, t0], indices before `first` set to `first`."""
    return [max(int(t0) - k * int(stride), int(first)) for k in range(int(frames) - 1, -1, -1)]


def context_indices_at(t0: int, frames: int, stride: int, first: int, trained_fps: float,
                       fps: float) -> list[int]:
    """Indices of a video at `fps` covering the span of `frames` frames at `stride` of a
    `trained_fps` video, ending at t0.

    Frame k (0 = oldest) is t0 - round((frames-1-k) * stride * fps / trained_fps) (halves round
    up), set to `first` when before it. With fps == trained_fps this is `context_indices`.
    Indices may repeat when the video's frame rate is lower than the trained one.
    """
    fps, trained_fps = float(fps), float(trained_fps)
    if fps <= 0 or trained_fps <= 0:
        raise ValueError(f"frame rates must be positive, got fps={fps:g}, trained_fps={trained_fps:g}")
    if fps == trained_fps:
        return context_indices(t0, frames, stride, first)
    out = []
    for k in range(int(frames)):
        back = math.floor((int(frames) - 1 - k) * int(stride) * fps / trained_fps + 0.5)
        out.append(max(int(t0) - back, int(first)))
    return out


def train_target_frames(candidates, k: int, rng: np.random.Generator) -> list[int]:
    """k distinct frames of `candidates` (sorted target frames, e.g. range(first, onset)) drawn
    uniformly, sorted; all of them when fewer."""
    cand = [int(c) for c in candidates]
    k = min(int(k), len(cand))
    return sorted(cand[int(i)] for i in rng.choice(len(cand), size=k, replace=False))


def eval_target_frames(candidates, n: int, bias: float) -> list[int]:
    """n distinct frames of `candidates` (sorted target frames, e.g. range(first, onset)) at
    quantiles ((i + 0.5) / n) ** bias of their positions; deterministic.

    bias > 1 prefers early frames (the paper evaluates on early pre-action frames). Where
    quantiles collide, a frame moves to the next free one; fewer candidates than n gives all of
    them (`sampling.min_pre_action` decides which events have enough to keep).
    """
    cand = [int(c) for c in candidates]
    length = len(cand)
    n = min(int(n), length)
    picks, prev = [], -1
    for i in range(n):
        q = ((i + 0.5) / n) ** float(bias)
        r = min(max(int(np.floor(q * length)), prev + 1), length - (n - i))
        picks.append(cand[r])
        prev = r
    return picks


def event_rng(seed: int, purpose: str, event_id: str) -> np.random.Generator:
    """A generator seeded by (seed, sha256 of purpose:event_id): per event, order-independent."""
    h = int.from_bytes(hashlib.sha256(f"{purpose}:{event_id}".encode()).digest()[:8], "little")
    return np.random.default_rng([int(seed), h])
