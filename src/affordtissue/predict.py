"""Live inference from a trained checkpoint (docs/design.md 7): video + tool + action -> heatmaps.

`AffordancePredictor.from_checkpoint(path)` rebuilds the decoder and the frozen encoders the
checkpoint's caches were made with, and refuses to run when the live encoders or clip settings
differ from those (naming each mismatch). The live path is the cache path, shared code and not
a copy: `video_io.preprocess_frames` (the decode stage's resize), `decode.context_indices`
(the decode stage's context frames, start-padded with the first frame),
`encoders.video.VideoEncoder.embed` (the embed stage's context selection, normalisation and
autocast), features rounded to float16 as the video store holds them, and the text prompt from
`encoders.text.build_prompt`. The decoder's (h, w) logits become probabilities (sigmoid) and are
resized to the frame with `targets.resize_heatmap`, as `metrics.score_frames` does.

Python API::

    from affordtissue.predict import AffordancePredictor
    predictor = AffordancePredictor.from_checkpoint("models/full/model.safetensors")
    heatmap = predictor.predict(frames, "hook", "dissect")  # frames (N, H, W, 3) uint8 RGB up to t0
    polygon = region_polygon(heatmap, 0.5)                   # (K, 2) x, y px, or None

`affordtissue predict` writes, into one output folder built beside its final place and renamed
there only when complete (so a failure leaves nothing behind): `heatmaps.npy` (T, H, W) float16
probabilities (or `heatmaps.h5` with a `frames` dataset), `regions.json` (per frame: the region
polygon, its area, the peak and its probability) and `overlay.mp4` (or `overlay/<frame>.png`).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import tempfile
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import cv2
import numpy as np
import torch

from .constants import ACTIONS, PAIR_NAMES, PAIRS, TOOLS
from .decode import context_indices
from .targets import resize_heatmap
from .video_io import FrameSource, VideoReadError, preprocess_frames

log = logging.getLogger(__name__)

DEFAULT_THRESHOLD = 0.5  # params eval.threshold: absolute, on sigmoid probabilities (metrics.py)


class PredictError(ValueError):
    """Bad prediction input: an unknown tool or action, mismatched frame sizes, no frames."""


class CheckpointMismatch(ValueError):
    """The checkpoint was trained on other encoders, weights, prompts or clip settings."""


@dataclass(frozen=True)
class ClipSpec:
    """The trained context: `frames` frames at `stride`, ending at t0, resized to `size` (h, w)."""

    frames: int
    stride: int
    size: tuple
    context: str = "clip"

    @property
    def span(self) -> int:
        """Source frames from the first context frame to t0 inclusive."""
        return (self.frames - 1) * self.stride + 1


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
# Regions


def region_contours(heatmap: np.ndarray, threshold: float = DEFAULT_THRESHOLD) -> list[np.ndarray]:
    """Outer contours of `heatmap >= threshold`, largest area first, as cv2 (K, 1, 2) int32
    arrays in pixel-index coordinates (every boundary pixel, no approximation)."""
    mask = (np.asarray(heatmap) >= threshold).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    # A one-pixel-wide region has zero contour area: its point count breaks the tie.
    return sorted(contours, key=lambda c: (cv2.contourArea(c), len(c)), reverse=True)


def contour_polygon(contour: np.ndarray, epsilon_frac: float = 0.005) -> np.ndarray:
    """A cv2 contour simplified by approxPolyDP (epsilon: a fraction of its perimeter, >= 0.5 px)
    as (K, 2) float32 (x, y) in continuous pixels (pixel centres at +0.5, as `targets`)."""
    eps = max(0.5, epsilon_frac * cv2.arcLength(contour, True))
    approx = cv2.approxPolyDP(contour, eps, True)
    return approx.reshape(-1, 2).astype(np.float32) + 0.5


def region_polygon(heatmap: np.ndarray, threshold: float = DEFAULT_THRESHOLD) -> np.ndarray | None:
    """The affordance region: the largest contour of `heatmap >= threshold` as a (K, 2) polygon
    (x, y px, continuous coordinates), or None when no pixel reaches the threshold."""
    contours = region_contours(heatmap, threshold)
    return contour_polygon(contours[0]) if contours else None


def region_record(heatmap: np.ndarray, threshold: float) -> dict:
    """JSON-ready summary of one heatmap: region polygon and area, peak point and value."""
    i, j = np.unravel_index(int(np.argmax(heatmap)), heatmap.shape)
    mask = heatmap >= threshold
    poly = region_polygon(heatmap, threshold)
    return {
        "polygon": None if poly is None else [[round(float(x), 2), round(float(y), 2)] for x, y in poly],
        "area_px": int(mask.sum()),
        "peak": [float(j) + 0.5, float(i) + 0.5],
        "peak_prob": round(float(heatmap[i, j]), 6),
    }


# ---------------------------------------------------------------------------------------------
# Checkpoint compatibility


def _clip_of_meta(meta: dict) -> dict:
    clip = (meta.get("samples") or {}).get("clip")
    if not clip:
        raise CheckpointMismatch("checkpoint metadata has no samples.clip (the decode settings it was "
                                 "trained on); it was saved without train.checkpoint_meta")
    return {"frames": int(clip["frames"]), "stride": int(clip["stride"]), "size": [int(v) for v in clip["size"]]}


def _clip_of_store(attrs: dict) -> dict:
    """The clip settings a video store records, whatever spelling it uses ({} when none)."""
    if isinstance(attrs.get("clip"), dict):
        c = attrs["clip"]
        return {k: c[k] for k in ("frames", "stride", "size") if k in c}
    return {k: attrs[f"clip_{k}"] for k in ("frames", "stride", "size") if f"clip_{k}" in attrs}


# Identity of a video encoder: what must agree between the store it trained on and the live one.
VISION_KEYS = ("encoder", "weights_sha256", "state_sha256", "stages", "amp", "mean", "std")
TEXT_KEYS = ("encoder", "weights_sha256", "revision", "dim")


def _norm(v):
    return json.loads(json.dumps(v, default=lambda o: o.tolist() if hasattr(o, "tolist") else list(o)))


def compare(trained: dict, live: dict, keys: Sequence[str], what: str) -> list[str]:
    """'what key: checkpoint X, live Y' for each key both record and disagree on."""
    return [f"{what} {k}: checkpoint {trained[k]!r}, live {live[k]!r}"
            for k in keys if k in trained and k in live and _norm(trained[k]) != _norm(live[k])]


def expectations_from_params(params: dict) -> dict:
    """The settings of a params.yaml a checkpoint must have been trained with, as dotted keys."""
    from .config import section

    clip, v, t = section(params, "clip"), section(params, "vision_encoder"), section(params, "text_encoder")
    return {"clip.frames": clip.frames, "clip.stride": clip.stride, "clip.size": list(clip.size),
            "vision_encoder.name": v.name, "vision_encoder.context": v.context,
            "vision_encoder.weights": v.weights_for(v.name), "text_encoder.name": t.name,
            "prompt.drop": list(section(params, "prompt").drop)}


def trained_settings(meta: dict) -> dict:
    """The checkpoint's settings under the same dotted keys as expectations_from_params."""
    clip, vs, ts = _clip_of_meta(meta), meta.get("video_store") or {}, meta.get("text_store") or {}
    return {"clip.frames": clip["frames"], "clip.stride": clip["stride"], "clip.size": clip["size"],
            "vision_encoder.name": vs.get("encoder"), "vision_encoder.context": vs.get("context", "clip"),
            "vision_encoder.weights": vs.get("weights"), "text_encoder.name": ts.get("encoder"),
            "prompt.drop": list(meta.get("prompt_drop", []))}


def check_expectations(meta: dict, expect: dict | None) -> None:
    """CheckpointMismatch naming every dotted setting of `expect` the checkpoint differs on."""
    if not expect:
        return
    have = trained_settings(meta)
    unknown = sorted(set(expect) - set(have))
    if unknown:
        raise ValueError(f"cannot check {unknown}; checkable settings: {sorted(have)}")
    bad = [f"{k}: checkpoint {have[k]!r}, expected {_norm(v)!r}" for k, v in expect.items()
           if _norm(have[k]) != _norm(v)]
    if bad:
        raise CheckpointMismatch("checkpoint was trained with other settings:\n  " + "\n  ".join(bad))


# ---------------------------------------------------------------------------------------------
# The predictor


@dataclass
class FramePrediction:
    """One predicted frame of a source: t0, its original frame and the decoder-size probabilities."""

    t0: int
    frame: np.ndarray          # (H, W, 3) uint8 RGB, the target frame
    probs: np.ndarray          # (h, w) float32 sigmoid probabilities at targets.size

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
        c = _clip_of_meta(meta)
        vs = meta.get("video_store") or {}
        self.clip = ClipSpec(c["frames"], c["stride"], tuple(c["size"]), vs.get("context", "clip"))
        targets = (meta.get("samples") or {}).get("targets") or {}
        self.target_size = tuple(int(v) for v in targets["size"]) if "size" in targets else None
        self.prompt_drop = tuple(meta.get("prompt_drop", ()))
        self.feature_dtype = torch.float16 if str(vs.get("dtype", "float16")) == "float16" else None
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
        `expectations_from_params`), e.g. {"clip.frames": 8}. Raises FileNotFoundError for a
        missing checkpoint, CheckpointMismatch when the checkpoint and the live encoders differ.
        """
        from .encoders.text import load_text_encoder
        from .encoders.video import load_video_encoder
        from .train import load_checkpoint

        path = Path(path)
        device = torch.device(device)
        model, model_args, meta = load_checkpoint(path, device)
        for key in ("video_store", "text_store"):
            if not meta.get(key):
                raise CheckpointMismatch(f"{path}: checkpoint metadata has no {key!r}; it cannot say which "
                                         f"encoders to run (save it with train.checkpoint_meta)")
        check_expectations(meta, expect)
        vs, ts = meta["video_store"], meta["text_store"]
        clip = _clip_of_meta(meta)
        problems = [f"clip {k}: decoded samples {clip[k]!r}, video store {v!r}"
                    for k, v in _clip_of_store(vs).items() if _norm(v) != _norm(clip[k])]
        venc = load_video_encoder(vs["encoder"], vision_weights or vs.get("weights", "none"),
                                  vs.get("stages"), int(vs.get("seed", 0)), device, vs.get("amp", "none"))
        problems += compare(vs, venc.info, VISION_KEYS, "vision")
        text_source = siglip2_model or (ts.get("weights") if ts.get("encoder") == "siglip2" else "")
        tenc = load_text_encoder(ts["encoder"], text_source or "", device)
        problems += compare(ts, tenc.info, TEXT_KEYS, "text")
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
        grid = shapes[-1 if self.model_args.get("tokens", "fine") == "coarse" else 0][1:]  # the token grid
        out = (grid[0] * int(self.model_args.get("patch", 1)), grid[1] * int(self.model_args.get("patch", 1)))
        if self.target_size is not None and tuple(out) != tuple(self.target_size):
            raise CheckpointMismatch(f"{path}: decoder output {out} differs from the trained targets.size "
                                     f"{self.target_size}")
        self.target_size = tuple(out)

    # -- the pieces ---------------------------------------------------------------------------

    def prompt(self, tool: str, action: str) -> str:
        """The prompt the text store holds for this pair (encoders.text.build_prompt)."""
        from .encoders.text import build_prompt, prompt_row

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
        """(T, H, W, 3) uint8 source frames -> (T, h, w, 3) at clip.size (the decode stage's resize)."""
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

    def context(self, n_frames: int, t0: int | None = None, first: int = 0) -> list[int]:
        """Indices of the context frames of t0 (default: the last) in a sequence of n_frames."""
        t0 = n_frames - 1 if t0 is None else int(t0)
        if not first <= t0 < first + n_frames:
            raise PredictError(f"t0 = {t0} is outside the {n_frames} frames given")
        return context_indices(t0, self.clip.frames, self.clip.stride, first)

    def predict(self, frames, tool: str, action: str, t0: int | None = None, full_size: bool = True) -> np.ndarray:
        """Heatmap for the target frame t0 (default: the last) of consecutive video frames.

        frames: (N, H, W, 3) uint8 RGB array or list of frames, in order, ending at or after t0;
        context frames before the first one repeat it (as the decode stage pads). Returns (H, W)
        float32 probabilities at the frames' size, or (h, w) at the decoder's when not full_size.
        """
        check_pair(tool, action)
        frames = _as_frames(frames)
        idx = self.context(len(frames), t0)
        probs = self.predict_clips(self.resize(frames[idx])[None], tool, action)[0]
        return resize_heatmap(probs, *frames.shape[1:3]) if full_size else probs

    def predict_source(self, source, tool: str, action: str, times: Iterable[int] | None = None,
                       batch_size: int = 8, every: int = 1) -> Iterator[FramePrediction]:
        """Predictions for frames `times` (default: every `every`-th frame from the first) of a
        video file or frame folder, in order, decoding the source once; `source` is a path or an
        open video_io.FrameSource. Errors are raised before the first prediction is yielded
        where they can be (unknown pair, unreadable source)."""
        check_pair(tool, action)
        if every < 1:
            raise PredictError(f"every must be >= 1, got {every}")
        src = source if isinstance(source, FrameSource) else FrameSource.open(source)
        try:
            yield from self._predict_stream(src, tool, action, times, batch_size, every)
        finally:
            if src is not source:
                src.close()

    def _predict_stream(self, src: FrameSource, tool, action, times, batch_size, every):
        first = src.first_index
        wanted = None if times is None else sorted({int(t) for t in times})
        if wanted is not None:
            if not wanted:
                raise PredictError("no frames to predict (empty list of times)")
            if wanted[0] < first:
                raise PredictError(f"{src.path}: frame {wanted[0]} requested but the source starts at frame {first}")
        stop = None if wanted is None else wanted[-1]
        small: deque = deque(maxlen=self.clip.span)  # (index, resized frame)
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
            idx = context_indices(i, self.clip.frames, self.clip.stride, first)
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


def iter_source(src: FrameSource, stop: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """(index, frame) from the source's first frame to `stop` (inclusive; default: its end).

    A video file's end is where decoding ends (its frame count is not trusted): a failed read
    of the next frame ends the stream; a requested `stop` past the end is an error.
    """
    i = src.first_index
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


# ---------------------------------------------------------------------------------------------
# Writing outputs


def _fresh_dir(out: Path, overwrite: bool) -> Path:
    if out.exists() and not (out.is_dir() and not any(out.iterdir())) and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".partial"))


def _move_into_place(work: Path, out: Path) -> None:
    if out.exists():
        shutil.rmtree(out) if out.is_dir() else out.unlink()
    os.replace(work, out)


def _frames_json(doc: dict) -> str:
    """JSON with one line per frame record (a long video stays greppable)."""
    head = json.dumps({k: v for k, v in doc.items() if k != "frames"}, indent=1)[:-2]
    body = ",\n".join("  " + json.dumps(r) for r in doc["frames"])
    return head + ',\n "frames": [\n' + body + "\n ]\n}\n"


def write_prediction(predictions: Iterable[FramePrediction], out, *, threshold: float = DEFAULT_THRESHOLD,
                     heatmap_format: str = "npy", overlay: str = "mp4", fps: float | None = None,
                     meta: dict | None = None, overwrite: bool = False) -> dict:
    """Write heatmaps, regions.json and an overlay for a stream of predictions into folder `out`.

    Everything is built in a temporary folder beside `out` and renamed into place at the end,
    so an error (a bad video, an interrupt) leaves no partial output. Returns the regions record.
    """
    from .figures import overlay as draw_overlay, write_png

    if heatmap_format not in ("npy", "h5"):
        raise ValueError(f"heatmap format {heatmap_format!r}; choose npy or h5")
    if overlay not in ("mp4", "png", "none"):
        raise ValueError(f"overlay {overlay!r}; choose mp4, png or none")
    out = Path(out)
    work = _fresh_dir(out, overwrite)
    try:
        lowres, frames_idx, records, size, writer = [], [], [], None, None
        for p in predictions:
            hm = p.heatmap
            if size is None:
                size = hm.shape
            rec = {"frame": int(p.t0), **region_record(hm, threshold)}
            if fps:
                rec["time_s"] = round(p.t0 / fps, 4)
            records.append(rec)
            lowres.append(p.probs.astype(np.float32))
            frames_idx.append(int(p.t0))
            if overlay != "none":
                img = draw_overlay(p.frame, hm, threshold=threshold)
                if overlay == "png":
                    write_png(work / "overlay" / f"{p.t0:06d}.png", img)
                else:
                    if writer is None:
                        writer = cv2.VideoWriter(str(work / "overlay.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                                                 float(fps or 25.0), (size[1], size[0]))
                        if not writer.isOpened():
                            raise RuntimeError(f"cannot open an mp4 writer in {work}")
                    writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        if writer is not None:
            writer.release()
            writer = None
        if not records:
            raise PredictError("no frames were predicted")
        # Full-size heatmaps from the kept decoder-size maps: memory holds one frame at a time.
        n, (height, width) = len(lowres), size
        if heatmap_format == "npy":
            arr = np.lib.format.open_memmap(work / "heatmaps.npy", mode="w+", dtype=np.float16, shape=(n, height, width))
            for k, lr in enumerate(lowres):
                arr[k] = resize_heatmap(lr, height, width)
            arr.flush()
            del arr
        else:
            import h5py

            with h5py.File(work / "heatmaps.h5", "w") as f:
                d = f.create_dataset("heatmaps", shape=(n, height, width), dtype=np.float16,
                                     chunks=(1, height, width), compression="gzip", compression_opts=4)
                for k, lr in enumerate(lowres):
                    d[k] = resize_heatmap(lr, height, width)
                f.create_dataset("frames", data=np.array(frames_idx, np.int64))
                f.attrs["threshold"] = threshold
                f.attrs["meta"] = json.dumps(meta or {})
        doc = {**(meta or {}), "threshold": threshold, "frame_size": [int(height), int(width)],
               "heatmaps": f"heatmaps.{heatmap_format}", "frames": records}
        (work / "regions.json").write_text(_frames_json(doc))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(work, 0o777 & ~umask)  # mkdtemp makes 0700; the output is an ordinary folder
        _move_into_place(work, out)
        return doc
    finally:
        if writer is not None:
            writer.release()
        if work.exists():
            shutil.rmtree(work, ignore_errors=True)


# ---------------------------------------------------------------------------------------------
# CLI


def parse_times(frames: Sequence[int] | None, seconds: Sequence[float] | None,
                fps: float | None) -> list[int] | None:
    """Target frame indices from --frames and --seconds (None when neither: every frame)."""
    out: list[int] = list(frames or [])
    if seconds:
        if not fps:
            raise PredictError("--seconds needs the source's frame rate (a frame folder has none: pass --fps)")
        out += [int(round(s * fps)) for s in seconds]
    return sorted(set(out)) if out else None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="trained decoder (.safetensors from the train stage)")
    p.add_argument("--video", required=True, help="video file or folder of frames")
    p.add_argument("--tool", required=True, help=f"one of {', '.join(TOOLS)}")
    p.add_argument("--action", required=True, help=f"one of {', '.join(ACTIONS)}")
    p.add_argument("--frames", type=int, nargs="+", help="target frame indices (default: every frame)")
    p.add_argument("--seconds", type=float, nargs="+", help="target times in seconds")
    p.add_argument("--every", type=int, help="predict every N-th frame")
    p.add_argument("--fps", type=float, help="frame rate of a frame folder (for --seconds and the overlay video)")
    p.add_argument("--out", required=True, help="output folder (heatmaps, regions.json, overlay)")
    p.add_argument("--heatmap-format", choices=("npy", "h5"), default="npy")
    p.add_argument("--overlay", choices=("mp4", "png", "none"), default="mp4")
    p.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD,
                   help="region = heatmap >= threshold (absolute probability, as eval.threshold)")
    p.add_argument("--params", help="a params.yaml the checkpoint must match (clip, encoders, prompt)")
    p.add_argument("--vision-weights", help="local path of the vision weights, when moved since training")
    p.add_argument("--siglip2-model", help="local folder of the SigLIP 2 text model, when moved")
    p.add_argument("--device", default="auto")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")


CLI_ERRORS = (PredictError, CheckpointMismatch, VideoReadError, FileNotFoundError, FileExistsError)


def run(args) -> int:
    from .config import load_params, resolve_device
    from .encoders.text import EncoderWeightsMissing

    try:
        # Cheap checks first: a bad pair, output or video fails before any encoder loads.
        check_pair(args.tool, args.action)
        out = Path(args.out)
        if out.exists() and not args.overwrite and not (out.is_dir() and not any(out.iterdir())):
            raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
        if not Path(args.video).exists():
            raise VideoReadError(f"{args.video}: video file or frame folder not found")
        with FrameSource.open(args.video) as src:
            fps = args.fps or src.fps or None
            times = parse_times(args.frames, args.seconds, fps)
            if times is not None and args.every:
                raise PredictError("--every cannot be combined with --frames/--seconds")
            expect = expectations_from_params(load_params(args.params)) if args.params else None
            predictor = AffordancePredictor.from_checkpoint(
                args.checkpoint, resolve_device(args.device), vision_weights=args.vision_weights,
                siglip2_model=args.siglip2_model, expect=expect)
            stream = predictor.predict_source(src, args.tool, args.action, times, args.batch_size,
                                              every=args.every or 1)
            meta = {"checkpoint": str(args.checkpoint), "video": str(args.video), "tool": args.tool,
                    "action": args.action, "fps": fps,
                    "clip": {"frames": predictor.clip.frames, "stride": predictor.clip.stride,
                             "size": list(predictor.clip.size), "context": predictor.clip.context}}
            t0 = time.perf_counter()
            doc = write_prediction(stream, out, threshold=args.threshold, heatmap_format=args.heatmap_format,
                                   overlay=args.overlay, fps=fps, meta=meta, overwrite=args.overwrite)
        n = len(doc["frames"])
        log.info("predicted %d frames in %.1f s -> %s (%d with a region >= %g)", n, time.perf_counter() - t0,
                 out, sum(r["polygon"] is not None for r in doc["frames"]), args.threshold)
        return 0
    except CLI_ERRORS + (EncoderWeightsMissing,) as e:
        log.error("%s", e)
        print(f"affordtissue predict: error: {e}", file=__import__("sys").stderr)
        return 2
