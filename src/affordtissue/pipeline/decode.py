"""The `decode` stage: manifest events -> one HDF5 store of model-ready samples and targets.

The store layout is `samples.py`'s. Per event (docs/design.md 3):
- target frames t0 in the pre-action range [first_frame, onset) (the rules: sampling.py): `sampling.train_frames`
  random draws for train events (the cache turns "random target frames" into K draws), and
  deterministic, early-biased quantiles for val (`val_frames`) and test (`eval_frames`); a
  concurrent event (manifest `kind`, train only) draws `train_frames` of its frames during the
  action, each a sample whose context ends there (t0 >= onset in the index);
- the context: `clip.frames` frames at `clip.stride` ending at t0, start-padded with the first
  frame, resized by `io.video.preprocess_frames` (the predictor's resize). A video whose samples
  were padded gets one warning naming it, the padded frames and samples, and, when the whole
  video is shorter than one clip's span, its frames against the span; the counts
  `padded_frames` and `padded_samples` total them;
- targets as geometry: the polygon in t0's coordinates (the event's track at t0, else the
  annotated keypoints), its centroid and the frame size. Heatmaps are made from these at load
  time (`samples.load_index` with the `targets` params), so changing the Gaussian's size
  retrains the decoder without re-decoding or re-embedding;
- training samples only: `augment.views` seeded, recorded augmented views (`augment.py`).

Each video is opened once and decoded in one forward pass. Every source frame some context
needs is resized once and appended to the store's `frames` (samples.py's layout "frames/2"), so
overlapping contexts, start padding and held-over stand-ins share one stored frame; a sample is
its row of `clip_frames`. Frames go to disk one chunk each as they are decoded (memory holds
the prefetch queue), and augmented views store only their record (pixels rebuilt at read time).
The pass goes on to the video's real end (its container's frame count is not trusted): an
event whose onset or annotated frame lies past it is a bad video naming the manifest row and
field, and the real frames per video are recorded in the `videos` attribute.
Gaps in a numbered frame folder fail unless `decode.missing_frames: hold`, where the last earlier
frame stands in; the index column `held` counts the stand-ins of each sample (its t0 included).
Rows are ordered by (split, manifest order, t0, view) whatever order videos finish in. The store
is built in a temporary file beside the output (`.<name>.p<pid>.*.tmp`) and renamed into place
only when complete; a run first removes such files that a killed run left behind.
Every video and track must lie under `data.root` (manifest.load_manifest's `root`).

Why one module: planning the rows, decoding each video once and writing the store share one
pass's state (`SampleBuffer`); the frame sources and sampling rules already live in io/ and data/.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import time
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from affordtissue import code_version
from affordtissue.config import (
    DECODE_SECTIONS,
    as_params,
    AugmentConfig,
    ClipConfig,
    DecodeConfig,
    SamplingConfig,
    SplitConfig,
    load_params,
)
from affordtissue.constants import SPLITS
from affordtissue.data import augment as aug
from affordtissue.data.manifest import (
    Event,
    ManifestError,
    _read_rows,
    labelled_frames,
    load_manifest,
    load_track,
)
from affordtissue.data.samples import (
    FrameWriter,
    SampleBuffer,
    compact_frames,
    write_attrs,
    write_index,
)

# The sampling rules live in sampling.py; these names stay importable from decode.
from affordtissue.data.sampling import (
    context_indices,
    eval_target_frames,
    event_rng,
    train_target_frames,
)
from affordtissue.data.targets import polygon_centroid
from affordtissue.io.atomic import replacing
from affordtissue.io.cores import usable_cores
from affordtissue.io.prefetch import Prefetch
from affordtissue.io.video import (
    FrameSource,
    VideoReadError,
    first_index,
    links_outside,
    preprocess_frames,
)

log = logging.getLogger(__name__)

# params.yaml sections this stage reads (dvc.yaml lists the same keys).
READS = DECODE_SECTIONS


# Threads that area-resize decoded frames (cv2 releases the GIL) beside the one decoding: the
# resize of a needed frame costs as much as decoding several (docs/benchmarks.md). With one
# (2 cores), the caller's thread resizes: a pool's hand-offs cost more than they give there.
RESIZE_THREADS = max(1, min(4, usable_cores() - 1))
PREFETCH_FRAMES = 32  # decoded frames the prefetch thread may run ahead of the resize


class DecodeError(ValueError):
    """An event cannot be sampled as the manifest says; the message names the manifest row."""


# ---------------------------------------------------------------------------------------------
# Planning: every output row, before any frame is decoded


@dataclass(frozen=True)
class Row:
    """One planned sample: an event, a target frame t0, a view (0 original, >= 1 augmented)."""

    split: str
    event_pos: int       # position of the event in the manifest
    event: Event
    t0: int
    view: int
    frames: tuple        # context frame indices (start-padded)
    padded: int = 0      # context frames before the video's first frame (its first frame repeats)

    @property
    def sample_id(self) -> str:
        return f"{self.event.event_id}@{self.t0}v{self.view}"


def _where(manifest: str, rows: dict, ev: Event) -> str:
    r = rows.get(ev.event_id)
    return f"{manifest or 'manifest'}: row {r if r is not None else '?'} (event {ev.event_id!r})"


def _manifest_rows(path) -> dict:
    """event_id -> row number as the manifest validator counts rows."""
    if not path:
        return {}
    try:
        return {str(raw.get("event_id")): i for i, raw in _read_rows(Path(path))}
    except Exception:  # the manifest already validated; row numbers are only for messages
        return {}


def target_candidates(ev: Event, track: np.ndarray | None) -> list[int]:
    """The event's possible target frames: [first_frame, last_frame] (an onset event's end before
    its onset; a concurrent event's from the onset on), less the frames its track leaves without
    an annotation."""
    end = ev.last_frame if ev.kind == "concurrent" else min(ev.last_frame, ev.onset_frame - 1)
    frames = range(ev.first_frame, end + 1)
    if track is None:
        return list(frames)
    labelled = labelled_frames(track)
    return [t for t in frames if t < len(labelled) and labelled[t]]


def plan_rows(events: list[Event], *, clip_frames: int, clip_stride: int, train_frames: int,
              val_frames: int, eval_frames: int, eval_bias: float, min_pre_action: int,
              on_short: str, seed: int, views: int, first_of: dict, manifest: str = "",
              row_numbers: dict | None = None, tracks: dict | None = None) -> tuple[list[Row], list[dict]]:
    """Rows in store order and the skipped events. `first_of`: video -> first frame index;
    `tracks`: event id -> keypoint track (load_track), whose unannotated frames are no targets."""
    row_numbers, tracks = row_numbers or {}, tracks or {}
    rows, skipped = [], []
    per_split = {"train": train_frames, "val": val_frames, "test": eval_frames}
    for pos, ev in enumerate(events):
        candidates = target_candidates(ev, tracks.get(ev.event_id))
        length = len(candidates)
        if ev.kind == "concurrent" and ev.split != "train":
            raise DecodeError(f"{_where(manifest, row_numbers, ev)}: a concurrent event in split {ev.split!r}; "
                              f"concurrent events are training data only")
        if ev.kind == "concurrent" and length == 0:
            skipped.append({"event_id": ev.event_id, "reason": "no_target_frame",
                            "detail": f"concurrent event {ev.event_id}: no annotated frame in [{ev.first_frame}, "
                                      f"{ev.last_frame}]"})
            continue
        if ev.kind == "onset" and length < min_pre_action:
            which = "frames"
            if ev.event_id in tracks or ev.last_frame != ev.onset_frame - 1:
                which = f"target frames (annotated frames in [{ev.first_frame}, {ev.last_frame}])"
            msg = (f"{_where(manifest, row_numbers, ev)}: pre-action range [{ev.first_frame}, "
                   f"{ev.onset_frame}) has {length} {which}, fewer than sampling.min_pre_action="
                   f"{min_pre_action}")
            if on_short != "skip":
                raise DecodeError(msg + " (set sampling.on_short: skip to skip such events)")
            log.warning("skip: %s", msg)
            skipped.append({"event_id": ev.event_id, "reason": "short_pre_action", "detail": msg})
            continue
        if ev.split == "train":
            t0s = train_target_frames(candidates, train_frames, event_rng(seed, "train_frames", ev.event_id))
        elif ev.split in per_split:
            t0s = eval_target_frames(candidates, per_split[ev.split], eval_bias)
        else:
            raise DecodeError(f"{_where(manifest, row_numbers, ev)}: no split assigned")
        n_views = 1 + (views if ev.split == "train" else 0)
        for t0 in t0s:
            first = first_of[ev.video]
            ctx = tuple(context_indices(t0, clip_frames, clip_stride, first))
            padded = sum(1 for k in range(clip_frames) if t0 - k * clip_stride < first)
            rows += [Row(ev.split, pos, ev, t0, v, ctx, padded) for v in range(n_views)]
    rows.sort(key=lambda r: (SPLITS.index(r.split), r.event_pos, r.t0, r.view))
    return rows, skipped


# ---------------------------------------------------------------------------------------------
# Targets


def _load_track(ev: Event, where: str) -> np.ndarray | None:
    try:
        track = load_track(ev)
    except ManifestError as e:  # `where` names the event already
        raise DecodeError(f"{where}: {str(e).removeprefix(f'event {ev.event_id!r}: ')}") from None
    if track is not None and track.shape[0] <= ev.last_frame:
        raise DecodeError(f"{where}: track {ev.track}: {track.shape[0]} frames, but target frames "
                          f"reach {ev.last_frame}")
    return track


def target_polygon(ev: Event, t0: int, track: np.ndarray | None) -> np.ndarray:
    """(4, 2) polygon in t0's pixels: the track at t0 when there is one, else the keypoints."""
    return np.array(track[t0] if track is not None else ev.keypoints, np.float64)


# ---------------------------------------------------------------------------------------------
# Decoding


def _decode_video(src: FrameSource, items: list, store: SampleBuffer, tracks: dict, *, clip_size,
                  augment: AugmentConfig) -> int:
    """Decode one video's rows (`items`: (store row, Row)) in one forward pass; frames decoded.

    Every source frame a context needs is area-resized once and appended to `frames` (a start
    pad or a held-over stand-in is the frame on disk that stands for it, stored once); a row is
    its context's rows of `frames`. An augmented view draws its record and transforms its
    polygon here; its pixels are rebuilt from the same frames when read (samples.read_clips).
    The frames are written in decoding order, so the video's rows of `frames` are one range.
    """
    on_disk = {f: src.source_index(f) for _, r in items for f in r.frames}
    needed = sorted(set(on_disk.values()))
    base = store.n_frames
    row_of = {f: base + k for k, f in enumerate(needed)}
    store.frames.resize(base + len(needed), axis=0)
    store.n_frames = base + len(needed)
    writer = FrameWriter(store.frames, base)
    expect = iter(needed)

    def decoded(pool):  # on the prefetch thread: decode; with a pool, start each frame's resize
        for idx, frame in src.iter_frames(needed):
            yield idx, (pool.submit(preprocess_frames, frame[None], clip_size) if pool else frame)
        src.end_index()  # decode on to the real end while the last resizes run (see _check_end)

    pool = (ThreadPoolExecutor(RESIZE_THREADS, thread_name_prefix="decode-resize")
            if RESIZE_THREADS > 1 else None)
    try:
        with Prefetch(decoded(pool), PREFETCH_FRAMES, "decode-prefetch") as frames_in:
            for idx, job in frames_in:
                assert idx == next(expect), f"{src.path}: frame {idx} out of order"
                writer.add(job.result()[0] if pool else preprocess_frames(job[None], clip_size)[0])
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    assert next(expect, None) is None, f"{src.path}: not every needed frame was decoded"
    store.last_sha256 = writer.sha256.hexdigest()
    height, width = src.size
    for i, r in sorted(items, key=lambda it: (it[1].t0, it[0])):
        poly = target_polygon(r.event, r.t0, tracks.get(r.event.event_id))
        if r.view > 0:
            rec = aug.sample_view(
                aug.view_rng(augment.seed, r.event.event_id, r.t0, r.view), height, width,
                polygon_centroid(poly), hflip=augment.hflip, scale=augment.scale,
                rotate_deg=augment.rotate_deg, translate=augment.translate,
                brightness=augment.brightness, contrast=augment.contrast)
            # aug.apply_view's polygon, without warping pixels nobody stores.
            poly = aug.transform_points(np.asarray(rec["matrix"], np.float64), poly)
            store.aug[i] = aug.record_json(rec)
        store.clip_frames[i] = [row_of[on_disk[f]] for f in r.frames]
        store.polygons[i] = poly
        store.centroids[i] = polygon_centroid(poly)
        store.frame_size[i] = (height, width)
        store.held[i] = src.held(r.frames)
        store.padded[i] = r.padded
        store.written[i] = True
    return max(on_disk) + 1 - src.first_index


def _warn_padded(src: FrameSource, items: list, last: int, clip: ClipConfig) -> None:
    """One warning for a video some of whose samples' contexts start before its first frame
    (padded with it, docs/design.md 3): the file, the padded frames and samples, and the video's
    frames against a clip's span when the video is shorter than one clip."""
    padded = [r.padded for _, r in items if r.padded]
    if not padded:
        return
    span = (clip.frames - 1) * clip.stride + 1
    frames = last - src.first_index + 1
    short = (f"; the video has {frames} frames, fewer than the {span} a clip spans "
             f"(clip.frames {clip.frames} at clip.stride {clip.stride}): every sample from it is padded"
             if frames < span else "")
    log.warning("decode: %s: %d context frames of %d of its %d samples lie before its first frame %d and "
                "repeat it (start padding)%s", src.path, sum(padded), len(padded), len(items), src.first_index,
                short)


def _check_end(src: FrameSource, items: list, manifest: str, row_numbers: dict) -> int:
    """The video's last real frame, once decoded (a video file is decoded on to its end: its
    container's frame count is not trusted); an event whose onset or annotated frame lies
    past it is a VideoReadError naming the manifest row and field."""
    last = src.end_index()
    events = sorted({r.event for _, r in items}, key=lambda e: (e.onset_frame, e.event_id))
    for ev in events:
        for name in ("onset_frame", "annot_frame"):
            value = getattr(ev, name)
            if value > last:
                raise VideoReadError(
                    f"{_where(manifest, row_numbers, ev)}: field {name}: frame {value} is past the "
                    f"last real frame {last} of {src.path} (where decoding ended)")
    return last


def _code_version() -> str:
    """Package version plus a hash of the code that shapes the store's pixels and targets."""
    from affordtissue.data import samples, sampling, targets
    from affordtissue.io import video as video_io

    return code_version([mod.__file__ for mod in (video_io, aug, targets, samples, sampling)] + [__file__])


def _check_videos(events: list[Event], manifest: str, row_numbers: dict, skip_bad: bool,
                  missing_frames: str = "error"):
    """Per video (first-appearance order): its events agree, and its first frame on disk.

    Returns (first frame index by video, bad videos found already). Cheap: lists frame folders,
    opens no video file (each is opened once, when it is decoded).
    """
    by_video: dict[str, list[Event]] = defaultdict(list)
    for ev in events:
        by_video[ev.video].append(ev)
    bad, first_of = {}, {}
    for video, evs in by_video.items():
        for ev in evs[1:]:
            if (ev.fps, ev.width, ev.height) != (evs[0].fps, evs[0].width, evs[0].height):
                raise DecodeError(
                    f"{_where(manifest, row_numbers, ev)}: video {video} has fps/size {ev.fps:g}, "
                    f"{ev.width}x{ev.height} here but {evs[0].fps:g}, {evs[0].width}x{evs[0].height} "
                    f"on {_where(manifest, row_numbers, evs[0])}")
        try:
            first_of[video] = first_index(video, missing_frames)
            late = [ev for ev in evs if ev.first_frame < first_of[video]]
            if late:
                raise VideoReadError(f"{video}: first frame on disk is {first_of[video]}, but "
                                     f"first_frame is {late[0].first_frame}")
        except VideoReadError as e:
            bad[video] = _bad_video(e, evs, manifest, row_numbers, skip_bad)
            first_of[video] = 0
    return first_of, bad


def decode_events(events: list[Event], out: str | Path, *, clip: ClipConfig,
                  sampling: SamplingConfig, augment: AugmentConfig, decode: DecodeConfig,
                  split: SplitConfig, manifest_path: str | Path | None = None) -> dict:
    """Decode validated events into the store at `out`; returns the counts (also in attrs)."""
    t_start = time.perf_counter()
    out = Path(out)
    manifest = str(manifest_path or "")
    row_numbers = _manifest_rows(manifest_path)
    params = {"clip": clip, "sampling": sampling, "augment": augment,
              "decode": decode, "split": split}
    params = json.loads(json.dumps({k: dataclasses.asdict(v) for k, v in params.items()}))
    skip_bad = decode.on_bad_video == "skip"

    first_of, bad_videos = _check_videos(events, manifest, row_numbers, skip_bad, decode.missing_frames)
    good = [ev for ev in events if ev.video not in bad_videos]
    tracks = {ev.event_id: _load_track(ev, _where(manifest, row_numbers, ev)) for ev in good if ev.track}
    rows, skipped = plan_rows(
        good, clip_frames=clip.frames, clip_stride=clip.stride, train_frames=sampling.train_frames,
        val_frames=sampling.val_frames, eval_frames=sampling.eval_frames,
        eval_bias=sampling.eval_bias, min_pre_action=sampling.min_pre_action,
        on_short=sampling.on_short, seed=sampling.seed,
        views=augment.views if augment.enabled else 0, first_of=first_of, manifest=manifest,
        row_numbers=row_numbers, tracks=tracks)
    if not rows:
        raise DecodeError(f"{manifest or 'events'}: no samples to decode "
                          f"({len(skipped)} short events, {len(bad_videos)} bad videos skipped)")

    with replacing(out) as final:  # removes what an interrupted run left, then builds beside `out`
        counts = _decode_into(final, rows, tracks, events, skipped, bad_videos, params, clip, augment, decode,
                              manifest, manifest_path, row_numbers, skip_bad)
    counts["seconds"] = round(time.perf_counter() - t_start, 3)
    _log_counts(out, counts)
    return counts


def _decode_into(final: Path, rows, tracks, events, skipped, bad_videos, params, clip, augment, decode,
                 manifest, manifest_path, row_numbers, skip_bad) -> dict:
    """Decode `rows` into a new store at `final`; a first pass writes a scratch store beside it,
    compacted into `final` when bad videos left rows unwritten."""
    scratch = final.with_name(final.name + ".scratch")
    store = dst = None
    try:
        store = SampleBuffer(scratch, len(rows), clip.frames, tuple(clip.px))
        items_of = defaultdict(list)
        for i, r in enumerate(rows):
            items_of[r.event.video].append((i, r))
        source_frames, videos, digests = 0, {}, []
        base = Path(manifest_path).resolve().parent if manifest_path else None
        t_start, every = time.perf_counter(), max(1, len(items_of) // 10)
        for k, (video, items) in enumerate(items_of.items()):
            if k and k % every == 0:  # a periodic line: the stage can run for minutes
                log.info("decode: %d/%d videos, %d samples (%.0f s)", k, len(items_of),
                         sum(len(v) for v in list(items_of.values())[:k]), time.perf_counter() - t_start)
            ev = items[0][1].event
            frames_before = store.n_frames
            try:
                with FrameSource.open(video, expected_fps=ev.fps, expected_size=(ev.height, ev.width),
                                      missing_frames=decode.missing_frames) as src:
                    source_frames += _decode_video(src, items, store, tracks, clip_size=tuple(clip.px),
                                                   augment=augment)
                    last = _check_end(src, items, manifest, row_numbers)
                    _warn_padded(src, items, last, clip)
                    name = os.path.relpath(video, base) if base is not None else str(video)
                    videos[name] = {"first_frame": int(src.first_index), "last_frame": int(last),
                                    "frames": int(last - src.first_index + 1 - src.missing),
                                    "missing": int(src.missing)}
                    digests.append(f"{name}\0{store.last_sha256}")
            except VideoReadError as e:
                evs = sorted({r.event for _, r in items}, key=lambda e_: e_.event_id)
                bad_videos[video] = _bad_video(e, evs, manifest, row_numbers, skip_bad)
                store.written[[i for i, _ in items]] = False
                store.truncate(frames_before)

        keep = store.written.copy()
        bad_ids = {eid for b in bad_videos.values() for eid in b["events"]}
        assert all(keep[i] or r.event.event_id in bad_ids for i, r in enumerate(rows)), "unwritten rows"
        if not keep.any():
            raise DecodeError(f"{manifest or 'events'}: every video was skipped as bad; no store written")
        if not store.rolled_back:
            f = store.f
        else:
            f = dst = compact_frames(store, final)
            store.f.close()
        kept_rows = [r for r, k in zip(rows, keep) if k]
        counts = _counts(events, kept_rows, skipped, bad_videos, source_frames)
        counts["held_frames"] = int(store.held[keep].sum())
        counts["held_samples"] = int((store.held[keep] > 0).sum())
        counts["padded_frames"] = int(store.padded[keep].sum())
        counts["padded_samples"] = int((store.padded[keep] > 0).sum())
        write_index(f, rows, keep, store)
        frames_sha256 = hashlib.sha256("\n".join(digests).encode()).hexdigest()
        write_attrs(f, params, [r.sample_id for r in kept_rows], manifest, counts, skipped, bad_videos,
                    videos, {r.event.event_id: float(r.event.fps) for r in kept_rows}, frames_sha256,
                    _code_version())
        f.close()
        if dst is None:
            os.replace(scratch, final)
        return counts
    finally:
        for h in (store.f if store is not None else None, dst):
            if h is not None:
                h.close()
        if scratch.exists():
            scratch.unlink()


def _bad_video(e: Exception, evs: list[Event], manifest: str, row_numbers: dict, skip: bool) -> dict:
    used = "; ".join(_where(manifest, row_numbers, ev) for ev in evs)
    msg = f"{e} [used by {used}]"
    if not skip:
        raise VideoReadError(msg + " (set decode.on_bad_video: skip to skip such videos)") from e
    log.warning("skip bad video: %s", msg)
    return {"detail": msg, "events": [ev.event_id for ev in evs]}


def _counts(events, rows, skipped, bad_videos, source_frames) -> dict:
    kept_events = {r.event.event_id for r in rows}
    return {
        "events": {s: sum(1 for e in events if e.split == s and e.event_id in kept_events) for s in SPLITS},
        "samples": {s: sum(1 for r in rows if r.split == s) for s in SPLITS},
        "views": sum(1 for r in rows if r.view > 0),
        "pairs": dict(sorted(Counter(f"{r.event.action}-{r.event.tool}" for r in rows if r.view == 0).items())),
        "skipped_short_events": sum(1 for s in skipped if s["reason"] == "short_pre_action"),
        "skipped_bad_videos": len(bad_videos),
        "skipped_bad_video_events": sum(len(b["events"]) for b in bad_videos.values()),
        "source_frames": int(source_frames),
    }


def _log_counts(out: Path, c: dict) -> None:
    log.info("decode: wrote %s in %.1fs", out, c["seconds"])
    log.info("  events per split: %s", c["events"])
    log.info("  samples per split: %s (%d augmented views)", c["samples"], c["views"])
    log.info("  skipped: %d short events, %d bad videos (%d events); %d source frames decoded",
             c["skipped_short_events"], c["skipped_bad_videos"], c["skipped_bad_video_events"],
             c["source_frames"])
    log.info("  held over: %d missing frames stood in for, in %d samples (decode.missing_frames)",
             c.get("held_frames", 0), c.get("held_samples", 0))
    log.info("  start padding: %d context frames before their video's first frame, in %d samples",
             c.get("padded_frames", 0), c.get("padded_samples", 0))


def check_frames_inside(events: list[Event], root, label: str) -> None:
    """DecodeError naming the first frame of a frame folder that is a link resolving outside
    `root` (the manifest's check resolves the folder, not the frames in it)."""
    for video in dict.fromkeys(ev.video for ev in events):
        bad = links_outside(video, root)
        if bad:
            entry, target = bad[0]
            raise DecodeError(f"{entry}: a link to {target}, outside {label} {root}"
                              + (f" ({len(bad)} such frames in {video})" if len(bad) > 1 else "")
                              + "; a frame outside it changes without DVC noticing: copy the frames in")


def decode_manifest(manifest: str | Path, out: str | Path, params: dict,
                    root: str | Path | None = None, own_files: bool = False) -> dict:
    """Validate a manifest and decode it with the params sections this stage reads.

    `root`: the folder every video must lie in (params `data.root`; the CLI passes it); None
    takes the manifest's folder. `own_files`: tracks may also lie in the manifest's folder (the
    import stage's output; the CLI passes True).
    """
    params = as_params(params)
    cfg = {name: getattr(params, name) for name in READS}
    events = load_manifest(manifest, cfg["split"].seed, dict(cfg["split"].fractions), root=root,
                           own_files=own_files)
    check_frames_inside(events, root if root is not None else Path(manifest).parent,
                        "data.root" if root is not None else "the manifest's folder")
    log.info("decode: %d events from %s", len(events), manifest)
    return decode_events(events, out, clip=cfg["clip"],
                         sampling=cfg["sampling"], augment=cfg["augment"], decode=cfg["decode"],
                         split=cfg["split"], manifest_path=manifest)


def add_arguments(parser) -> None:
    parser.add_argument("--params", default="params.yaml", help="params file (reads %s)" % ", ".join(READS))
    parser.add_argument("--manifest", required=True,
                        help="event manifest (CSV or JSONL): the import stage's, whose folder may hold its tracks")
    parser.add_argument("--out", default="data/decoded/samples.h5", help="output HDF5 store")


def run(args) -> int:
    params = load_params(args.params)
    data = params.get("data") or {}
    root = data.get("root") if isinstance(data, dict) else None
    decode_manifest(args.manifest, args.out, params, root=root, own_files=True)
    return 0
