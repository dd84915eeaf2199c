"""Live inference from a trained checkpoint (docs/design.md 7): video + tool + action -> heatmaps.

`AffordancePredictor.from_checkpoint(path)` rebuilds the decoder and the frozen encoders the
checkpoint's caches were made with, and refuses to run when the live encoders or clip settings
differ from those (naming each mismatch, `compat`). The live path is the cache path, shared code
and not a copy: `io.video.preprocess_frames` (the decode stage's resize), `sampling.context_indices`
(the decode stage's context frames, start-padded with the first frame),
`encoders.video.VideoEncoder.embed` (the embed stage's context selection, normalisation and
autocast), features rounded to float16 as the video store holds them, and the text prompt from
`data.prompts.build_prompt`. The decoder's (h, w) logits become probabilities (sigmoid) and are
resized to the frame with `targets.resize_heatmap`, as `metrics.score_frames` does.
`predictor.region` is the region rule the checkpoint was scored with (`regions.RegionRule`).

Python API::

    from affordtissue.inference.predictor import AffordancePredictor
    from affordtissue.data.regions import region_polygon
    predictor = AffordancePredictor.from_checkpoint("models/full/model.safetensors")
    heatmap = predictor.predict(frames, "hook", "dissect")  # frames (N, H, W, 3) uint8 RGB up to t0
    polygon = region_polygon(heatmap, predictor.region)      # (K, 2) x, y px, or None
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import torch

from affordtissue.constants import ACTIONS, PAIRS, TOOLS
from affordtissue.data.compat import differences
from affordtissue.data.regions import RegionRule
from affordtissue.data.sampling import context_indices, context_indices_at
from affordtissue.data.targets import resize_heatmap
from affordtissue.io.video import FrameSource, VideoReadError, preprocess_frames
from affordtissue.model.checkpoint import (
    CheckpointMismatch,
    check_expectations,
    clip_of_meta,
)
from affordtissue.model.decoders import output_size

log = logging.getLogger(__name__)

# What must agree between the store a checkpoint was trained on and the live encoder.
# hub_id / hub_revision: a timm- or hf- model's id and the commit its files came from.
VISION_KEYS = ("encoder", "hub_id", "hub_revision", "weights_sha256", "state_sha256", "stages", "amp", "mean", "std")
TEXT_KEYS = ("encoder", "hub_id", "hub_revision", "weights_sha256", "revision", "dim")


class PredictError(ValueError):
    """Bad prediction input: an unknown tool or action, mismatched frame sizes, no frames."""


@dataclass(frozen=True)
class ClipSpec:
    """The trained context: `frames` frames at `stride` frames of a `fps` video (None: unknown),
    ending at t0, resized to `size` (h, w)."""

    frames: int
    stride: int
    size: tuple
    context: str = "clip"
    fps: float | None = None

    @property
    def span(self) -> int:
        """Source frames from the first context frame to t0 inclusive."""
        return (self.frames - 1) * self.stride + 1

    @property
    def span_s(self) -> float | None:
        """The context's time span in seconds (first context frame to t0)."""
        return None if not self.fps else (self.frames - 1) * self.stride / self.fps

    def resampled(self, fps: float | None) -> bool:
        """Whether a video at `fps` needs its context frames picked by time (another rate)."""
        return bool(fps and self.fps and float(fps) != float(self.fps))

    def indices(self, t0: int, first: int = 0, fps: float | None = None) -> list[int]:
        """Context frame indices of t0 in a video at `fps`: the trained time span (sampling.
        context_indices_at) when its rate differs from the trained one, else the trained stride."""
        if self.resampled(fps):
            return context_indices_at(t0, self.frames, self.stride, first, self.fps, fps)
        return context_indices(t0, self.frames, self.stride, first)

    def span_at(self, fps: float | None) -> int:
        """Frames of a video at `fps` from the first context frame to t0 inclusive."""
        idx = self.indices(10 ** 9, 0, fps)  # far from the start: no padding
        return idx[-1] - idx[0] + 1


def check_pair(tool: str, action: str) -> int:
    """Index of (action, tool) in constants.PAIRS; PredictError listing the valid ones otherwise."""
    if tool not in TOOLS:
        raise PredictError(f"unknown tool {tool!r}; valid tools: {', '.join(TOOLS)}")
    if action not in ACTIONS:
        raise PredictError(f"unknown action {action!r}; valid actions: {', '.join(ACTIONS)}")
    if (action, tool) not in PAIRS:
        raise PredictError(f"the {tool} does not {action} in this model; valid tool/action pairs: "
                           + ", ".join(f"{t}/{a}" for a, t in PAIRS))
    return PAIRS.index((action, tool))



# ---------------------------------------------------------------------------------------------
# The predictor


@dataclass
class FramePrediction:
    """One predicted frame of a source: t0, its original frame and the decoder-size probabilities."""

    t0: int
    frame: np.ndarray          # (H, W, 3) uint8 RGB, the target frame
    probs: np.ndarray          # (h, w) float32 sigmoid probabilities at targets.px

    @property
    def heatmap(self) -> np.ndarray:
        """(H, W) float32 probabilities at the frame's size (targets.resize_heatmap)."""
        return resize_heatmap(self.probs, *self.frame.shape[:2])


@dataclass
class Timings:
    """Seconds spent per stage by the last call (encoder: preprocess + backbone; decoder)."""

    encoder_s: float = 0.0
    decoder_s: float = 0.0
    clips: int = 0


class AffordancePredictor:
    """A trained decoder with its frozen encoders, run live on raw frames."""

    def __init__(self, model, model_args: dict, meta: dict, video_encoder, text_encoder, device="cpu"):
        self.model, self.model_args, self.meta = model.eval(), model_args, meta
        self.video_encoder, self.text_encoder = video_encoder, text_encoder
        self.device = torch.device(device)
        c = clip_of_meta(meta)
        vs = meta.get("video_store") or {}
        fps = meta.get("fps")
        self.clip = ClipSpec(c["frames"], c["stride"], tuple(c["px"]), vs.get("context", "clip"),
                             float(fps) if isinstance(fps, (int, float)) else None)
        decode = (meta.get("samples") or {}).get("decode") or {}
        self.missing_frames = decode.get("missing_frames", "error")  # gaps in frame folders, as decode
        targets = (meta.get("samples") or {}).get("targets") or {}
        self.target_size = tuple(int(v) for v in targets["px"]) if "px" in targets else None
        self.prompt_drop = tuple(meta.get("prompt_drop", ()))
        self.feature_dtype = torch.float16 if str(vs.get("dtype", "float16")) == "float16" else None
        self.region = RegionRule.from_meta(meta)  # the rule the checkpoint's metrics were scored with
        self.timings = Timings()
        self._text: dict[int, torch.Tensor] = {}

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def from_checkpoint(cls, path, device="cpu", *, vision_weights: str | None = None,
                        siglip2_model: str | None = None, expect: dict | None = None) -> "AffordancePredictor":
        """Load a checkpoint and the encoders its caches were built with.

        vision_weights / siglip2_model: where the encoder weights are on this machine when not
        where the checkpoint's stores recorded them (their sha256 must still match).
        expect: dotted settings the checkpoint must have been trained with (see
        `model.checkpoint.expectations`), e.g. {"clip.frames": 8}. Raises FileNotFoundError for a
        missing checkpoint, CheckpointMismatch when the checkpoint and the live encoders differ.
        """
        from affordtissue.encoders.text import load_text_encoder
        from affordtissue.encoders.video import load_video_encoder
        from affordtissue.model.checkpoint import load_checkpoint

        path = Path(path)
        device = torch.device(device)
        model, model_args, meta = load_checkpoint(path, device)
        for key in ("video_store", "text_store"):
            if not meta.get(key):
                raise CheckpointMismatch(f"{path}: checkpoint metadata has no {key!r}; it cannot say which "
                                         f"encoders to run (save it with checkpoint.checkpoint_meta)")
        check_expectations(meta, expect)
        vs, ts = meta["video_store"], meta["text_store"]
        clip = clip_of_meta(meta)
        # The video store records the clip as attributes clip_frames, clip_stride, clip_size.
        stored = {k: vs[a] for k, a in (("frames", "clip_frames"), ("stride", "clip_stride"), ("px", "clip_size")) if a in vs}
        problems = ["clip " + d for d in differences(stored, clip,
                                                     labels=("video store", "decoded samples"))]
        venc = load_video_encoder(vs["encoder"], vision_weights or vs.get("weights", "none"),
                                  vs.get("stages"), int(vs.get("seed", 0)), device, vs.get("amp", "none"))
        problems += ["vision " + d for d in differences(venc.info, {k: vs[k] for k in VISION_KEYS if k in vs and k in venc.info},
                                                      labels=("live", "checkpoint"))]
        text_source = siglip2_model or (ts.get("weights") if ts.get("encoder") == "siglip2" else "")
        revision = ts.get("revision") if ts.get("encoder") == "siglip2" and ts.get("revision") != "local folder" else None
        hf_text = (siglip2_model or ts.get("weights")) if str(ts["encoder"]).startswith("hf-") else None
        tenc = load_text_encoder(ts["encoder"], text_source or "", device, revision=revision, weights=hf_text)
        problems += ["text " + d for d in differences(tenc.info, {k: ts[k] for k in TEXT_KEYS if k in ts and k in tenc.info},
                                                    labels=("live", "checkpoint"))]
        if problems:
            raise CheckpointMismatch(f"{path}: checkpoint was trained on other encoders or clip settings "
                                     f"than this run would use:\n  " + "\n  ".join(problems))
        self = cls(model, model_args, meta, venc, tenc, device)
        self._check_shapes(path)
        log.info("predictor: %s decoder from %s; vision %s (%s), text %s; clip %d frames x stride %d at %s",
                 model_args.get("decoder"), path, vs["encoder"], venc.info.get("weights"), ts["encoder"],
                 self.clip.frames, self.clip.stride, tuple(self.clip.size))
        return self

    def _check_shapes(self, path) -> None:
        shapes = self.video_encoder.feature_shapes(self.clip.frames, self.clip.size, self.clip.context)
        channels = [s[0] for s in shapes]
        want = [int(c) for c in self.model_args["feat_channels"]]
        if channels != want:
            raise CheckpointMismatch(f"{path}: live encoder gives feature channels {channels}, the decoder "
                                     f"was trained on {want}")
        out = output_size([s[1:] for s in shapes], self.model_args["tokens"], int(self.model_args["patch"]))
        if self.target_size is not None and tuple(out) != tuple(self.target_size):
            raise CheckpointMismatch(f"{path}: decoder output {out} differs from the trained targets.px "
                                     f"{self.target_size}")
        self.target_size = tuple(out)

    # -- the pieces ---------------------------------------------------------------------------

    def prompt(self, tool: str, action: str) -> str:
        """The prompt the text store holds for this pair (data.prompts.build_prompt)."""
        from affordtissue.data.prompts import build_prompt, prompt_row

        pair = check_pair(tool, action)
        ts = self.meta["text_store"]
        stored = ts.get("prompts")
        row = prompt_row(pair, self.prompt_drop)
        if "template" in ts and "surgery" in ts:
            text = build_prompt(ts["template"], ts["surgery"], tool, action, self.prompt_drop)
            if stored is not None and stored[row] != text:
                raise CheckpointMismatch(f"prompt for {tool}/{action}: text store {stored[row]!r}, "
                                         f"build_prompt gives {text!r}")
            return text
        if stored is None:
            raise CheckpointMismatch("checkpoint's text store records neither the prompt template nor the prompts")
        return stored[row]

    def text_embedding(self, tool: str, action: str) -> torch.Tensor:
        """(1, D) float32 embedding of the pair's prompt, computed once per pair."""
        pair = check_pair(tool, action)
        if pair not in self._text:
            emb = self.text_encoder.encode([self.prompt(tool, action)])
            self._text[pair] = torch.as_tensor(np.asarray(emb, np.float32)).to(self.device)
        return self._text[pair]

    def resize(self, frames) -> np.ndarray:
        """(T, H, W, 3) uint8 source frames -> (T, h, w, 3) at clip.px (the decode stage's resize)."""
        return preprocess_frames(np.asarray(frames), self.clip.size)

    @torch.inference_mode()
    def features(self, clips: np.ndarray) -> list[torch.Tensor]:
        """(B, F, h, w, 3) uint8 resized clips -> [(B, C, h', w') float32], rounded as the cache is."""
        feats = self.video_encoder.embed(clips, self.clip.context)
        if self.feature_dtype is not None:
            feats = [f.to(self.feature_dtype).float() for f in feats]
        return feats

    @torch.inference_mode()
    def predict_clips(self, clips: np.ndarray, tool: str, action: str) -> np.ndarray:
        """(B, F, h, w, 3) uint8 resized context clips -> (B, h_t, w_t) float32 probabilities."""
        clips = np.asarray(clips)
        if clips.ndim != 5 or clips.shape[1] != self.clip.frames or tuple(clips.shape[2:4]) != tuple(self.clip.size):
            raise PredictError(f"clips must be (B, {self.clip.frames}, {self.clip.size[0]}, {self.clip.size[1]}, 3) "
                               f"uint8, got {clips.shape}")
        text = self.text_embedding(tool, action)
        t0 = time.perf_counter()
        feats = self.features(clips)
        t1 = time.perf_counter()
        logits = self.model(feats, text.expand(len(clips), -1))  # (B, h, w)
        probs = torch.sigmoid(logits.float()).cpu().numpy()
        t2 = time.perf_counter()
        self.timings = Timings(t1 - t0, t2 - t1, len(clips))
        return probs

    def context(self, n_frames: int, t0: int | None = None, first: int = 0, fps: float | None = None) -> list[int]:
        """Indices of the context frames of t0 (default: the last) in a sequence of n_frames of
        a video at `fps` (None: the trained rate)."""
        t0 = n_frames - 1 if t0 is None else int(t0)
        if not first <= t0 < first + n_frames:
            raise PredictError(f"t0 = {t0} is outside the {n_frames} frames given")
        return self.clip.indices(t0, first, fps)

    def predict(self, frames, tool: str, action: str, t0: int | None = None, full_size: bool = True,
                fps: float | None = None) -> np.ndarray:
        """Heatmap for the target frame t0 (default: the last) of consecutive video frames.

        frames: (N, H, W, 3) uint8 RGB array or list of frames, in order, ending at or after t0;
        context frames before the first one repeat it (as the decode stage pads). fps: the
        frames' rate, when it is not the trained one (the context then covers the trained time
        span). Returns (H, W) float32 probabilities at the frames' size, or (h, w) at the
        decoder's when not full_size.
        """
        check_pair(tool, action)
        frames = _as_frames(frames)
        idx = self.context(len(frames), t0, fps=fps)
        probs = self.predict_clips(self.resize(frames[idx])[None], tool, action)[0]
        return resize_heatmap(probs, *frames.shape[1:3]) if full_size else probs

    def predict_source(self, source, tool: str, action: str, times: Iterable[int] | None = None,
                       batch_size: int = 8, every: int = 1, fps: float | None = None) -> Iterator[FramePrediction]:
        """Predictions for frames `times` (default: every `every`-th frame from the first) of a
        video file or frame folder, in order, decoding the source once; `source` is a path or an
        open io.video.FrameSource (a path opens with the checkpoint's decode.missing_frames
        policy). fps: the source's frame rate when it records none (a frame folder); a rate
        other than the trained one takes the frames that cover the trained time span. Errors
        are raised before the first prediction is yielded where they can be."""
        check_pair(tool, action)
        if every < 1:
            raise PredictError(f"every must be >= 1, got {every}")
        src = source if isinstance(source, FrameSource) else FrameSource.open(source, missing_frames=self.missing_frames)
        try:
            yield from self._predict_stream(src, tool, action, times, batch_size, every, fps or src.fps)
        finally:
            if src is not source:
                src.close()

    def describe_context(self, fps: float | None) -> str:
        """One line saying which frames the context takes at a source rate `fps`."""
        c = self.clip
        if not c.fps:
            return (f"context: {c.frames} frames every {c.stride} frames (the checkpoint records no training "
                    f"frame rate: frames are taken at the trained stride whatever the source's rate)")
        if not fps:
            return (f"context: {c.frames} frames every {c.stride} frames, trained at {c.fps:g} fps; the source's "
                    f"rate is unknown (pass its fps), so it is taken to be {c.fps:g} fps")
        if not c.resampled(fps):
            return f"context: {c.frames} frames every {c.stride} frames ({c.span_s:g} s at {c.fps:g} fps)"
        step = c.stride * fps / c.fps
        return (f"context: the source runs at {fps:g} fps, the checkpoint was trained at {c.fps:g} fps: "
                f"{c.frames} frames about {step:g} source frames ({c.stride / c.fps:g} s) apart, covering "
                f"the trained {c.span_s:g} s")

    def _predict_stream(self, src: FrameSource, tool, action, times, batch_size, every, fps=None):
        first = src.first_index
        wanted = None if times is None else sorted({int(t) for t in times})
        if wanted is not None:
            if not wanted:
                raise PredictError("no frames to predict (empty list of times)")
            if wanted[0] < first:
                raise PredictError(f"{src.path}: frame {wanted[0]} requested but the source starts at frame {first}")
        stop = None if wanted is None else wanted[-1]
        log.info("%s", self.describe_context(fps))
        small: deque = deque(maxlen=self.clip.span_at(fps))  # (index, resized frame)
        pending: list = []

        def flush():
            probs = self.predict_clips(np.stack([c for _, _, c in pending]), tool, action)
            out = [FramePrediction(t, f, p) for (t, f, _), p in zip(pending, probs)]
            pending.clear()
            return out

        want = set(wanted) if wanted is not None else None
        for i, frame in iter_source(src, stop):
            small.append((i, self.resize(frame[None])[0]))
            if (i not in want) if want is not None else (i - first) % every:
                continue
            by_index = dict(small)
            idx = self.clip.indices(i, first, fps)
            pending.append((i, frame, np.stack([by_index[j] for j in idx])))
            if len(pending) >= batch_size:
                yield from flush()
        if pending:
            yield from flush()


def _as_frames(frames) -> np.ndarray:
    """(N, H, W, 3) uint8 from an array or a list of frames; PredictError on empty or mixed sizes."""
    if isinstance(frames, np.ndarray):
        arr = frames
    else:
        frames = list(frames)
        if not frames:
            raise PredictError("no frames given")
        sizes = [np.asarray(f).shape for f in frames]
        for k, s in enumerate(sizes):
            if s != sizes[0]:
                raise PredictError(f"frame {k} has shape {s}, frame 0 had {sizes[0]}: all frames of a video "
                                   f"must have the same size")
        arr = np.stack([np.asarray(f) for f in frames])
    if arr.ndim == 3 and arr.shape[-1] == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
        raise PredictError(f"frames must be (N, H, W, 3) uint8 RGB, got {arr.shape} {arr.dtype}")
    if len(arr) == 0:
        raise PredictError("no frames given")
    return arr


def iter_source(src: FrameSource, stop: int | None = None, start: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """(index, frame) from `start` (default: the source's first frame) to `stop` (inclusive;
    default: its end).

    A video file's end is where decoding ends (its frame count is not trusted): a failed read
    of the next frame ends the stream; a requested `stop` past the end is an error.
    """
    i = src.first_index if start is None else max(int(start), src.first_index)
    while stop is None or i <= stop:
        if src.last_index is not None and i > src.last_index and stop is None:
            return
        try:
            for item in src.iter_frames([i]):
                yield item
        except VideoReadError:
            if src.last_index is not None and i == src.last_index + 1:
                if stop is None:
                    return
                raise VideoReadError(f"{src.path}: frame {stop} requested but the source ends at frame "
                                     f"{src.last_index}") from None
            raise
        i += 1
