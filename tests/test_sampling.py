"""sampling.py: the context and target-frame rules shared by decode and predict, and the context
measured in time for a video at another frame rate."""

from __future__ import annotations

import numpy as np
import pytest

from affordtissue.data import sampling
from affordtissue.data.sampling import (
    context_indices,
    context_indices_at,
    eval_target_frames,
    event_rng,
    train_target_frames,
)
from affordtissue.pipeline import decode


def test_decode_uses_the_sampling_module():
    # One copy of each rule: decode re-exports sampling's functions (same objects).
    assert decode.context_indices is sampling.context_indices
    assert decode.train_target_frames is sampling.train_target_frames
    assert decode.eval_target_frames is sampling.eval_target_frames


def test_context_indices_hand_computed():
    assert context_indices(5, 4, 2) == [0, 1, 3, 5]
    assert context_indices(12, 4, 2, 10) == [10, 10, 10, 12]


def test_event_rng_draws_are_the_ones_decode_made():
    # Pinned draws: moving the helper out of decode.py must not change a single training frame.
    assert train_target_frames(range(20, 40), 3, event_rng(0, "train_frames", "a1")) == \
        train_target_frames(range(20, 40), 3, np.random.default_rng([0, int.from_bytes(
            __import__("hashlib").sha256(b"train_frames:a1").digest()[:8], "little")]))
    a = event_rng(0, "train_frames", "e").integers(0, 1 << 30, 3).tolist()
    assert a == event_rng(0, "train_frames", "e").integers(0, 1 << 30, 3).tolist()
    assert a != event_rng(1, "train_frames", "e").integers(0, 1 << 30, 3).tolist()
    assert eval_target_frames(range(10, 30), 4, 2.0) == [10, 12, 17, 25]


def test_context_at_one_fps_training_on_a_25_fps_video():
    # Trained on 1 fps frames, stride 1, 8 frames: 7 s of video. On a 25 fps video the same
    # span is frames 25 apart (one second).
    got = context_indices_at(500, 8, 1, 0, 1.0, 25.0)
    assert got == [500 - 25 * k for k in range(7, -1, -1)]
    assert np.all(np.diff(got) == 25)
    # Start padding as context_indices: indices before the first frame are the first frame.
    assert context_indices_at(60, 8, 1, 10, 1.0, 25.0) == [10, 10, 10, 10, 10, 10, 35, 60]


@pytest.mark.parametrize("t0,frames,stride,first", [(200, 8, 6, 0), (5, 8, 6, 0), (130, 8, 6, 100),
                                                     (7, 4, 2, 3), (0, 1, 1, 0)])
def test_context_at_the_trained_rate_is_context_indices(t0, frames, stride, first):
    assert context_indices_at(t0, frames, stride, first, 25.0, 25.0) == context_indices(t0, frames, stride, first)
    assert context_indices_at(t0, frames, stride, first, 29.97, 29.97) == context_indices(t0, frames, stride, first)


def test_context_at_other_rates_rounds_to_the_nearest_frame():
    # Trained at 25 fps, stride 6 (0.24 s); played at 10 fps: 2.4 frames back per step.
    # offsets round(2.4 k) for k = 3..0 -> 7 (7.2), 5 (4.8), 2 (2.4), 0; halves round up.
    assert context_indices_at(100, 4, 6, 0, 25.0, 10.0) == [93, 95, 98, 100]
    assert context_indices_at(100, 3, 1, 0, 2.0, 1.0) == [99, 99, 100]    # 1.0, 0.5 -> 1, 1 (up)
    # A slower video than trained: indices may repeat (the span is shorter than a frame).
    assert context_indices_at(100, 4, 1, 0, 25.0, 1.0) == [100, 100, 100, 100]
    # The span in seconds is kept: (frames-1) * stride / trained_fps.
    got = context_indices_at(1000, 8, 6, 0, 25.0, 30.0)
    assert abs((got[-1] - got[0]) / 30.0 - 7 * 6 / 25.0) <= 0.5 / 30.0
    with pytest.raises(ValueError, match="positive"):
        context_indices_at(10, 4, 1, 0, 0.0, 25.0)
