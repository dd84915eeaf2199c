"""One check of cache compatibility for every consumer (train, evaluate, ablate, predict).

A video store's features depend on the attributes in `VIDEO_FEATURE_KEYS`, a text store's on
`TEXT_FEATURE_KEYS`. A consumer states what it expects (from params, from a checkpoint's record
of the stores it trained on, or from a live encoder) and `check` refuses any difference, naming
each one as `attribute: stored X, expected Y`.
"""

from __future__ import annotations

import json

# Everything that changes the features a video store holds.
VIDEO_FEATURE_KEYS = (
    "encoder", "weights", "weights_sha256", "state_sha256", "seed", "stages", "clip_frames",
    "clip_stride", "clip_size", "context", "amp", "amp_requested", "preprocessing", "mean", "std", "fingerprint",
)
# Everything that changes a text store's rows.
TEXT_FEATURE_KEYS = ("encoder", "weights", "weights_sha256", "revision", "dim", "template", "surgery", "prompts")


def jsonable(value):
    """A value as JSON (and Zarr attributes) hold it (tuples become lists), so stored and
    expected compare."""
    return json.loads(json.dumps(value, default=lambda o: o.tolist() if hasattr(o, "tolist") else list(o)))


class Incompatible(ValueError):
    """Stored attributes differ from what the consumer expects."""


def differences(stored: dict, expected: dict, keys=None, labels=("stored", "expected")) -> list[str]:
    """'key: stored X, expected Y' for each key of `expected` (restricted to `keys` when given)
    whose stored value differs or is not stored; `labels` names the two sides."""
    have, want_label = labels
    out = []
    for key, want in expected.items():
        if keys is not None and key not in keys:
            continue
        if key not in stored:
            out.append(f"{key}: not {have}, {want_label} {jsonable(want)!r}")
        elif jsonable(stored[key]) != jsonable(want):
            out.append(f"{key}: {have} {jsonable(stored[key])!r}, {want_label} {jsonable(want)!r}")
    return out


def check(what: str, stored: dict, expected: dict, keys=None, fix: str = "", error=Incompatible) -> None:
    """Raise `error` naming `what` and every difference (see `differences`)."""
    bad = differences(stored, expected, keys)
    if bad:
        raise error(f"{what} does not match what this run expects{f' ({fix})' if fix else ''}:\n  "
                    + "\n  ".join(bad))


def video_expectation(v, clip, encoder: str, context: str) -> dict:
    """What the vision_encoder (`v`) and clip sections say a video store for `encoder`/`context`
    must record."""
    out = {"encoder": encoder, "context": context, "clip_frames": clip.frames, "clip_stride": clip.stride,
           "clip_size": list(clip.px), "stages": v.stages_for(encoder), "amp_requested": v.amp}
    if encoder != "pixels":
        out.update(weights=v.weights_for(encoder), seed=v.seed)
        from affordtissue.encoders.weights import live_weights_sha256

        # The weights file's bytes as they are now: a file overwritten since the store was built
        # is a mismatch (re-run the embed stage), not features of other weights.
        live = live_weights_sha256(encoder, out["weights"])
        if live is not None:
            out["weights_sha256"] = live
    return out
