"""The decoded-sample store: one HDF5 file that every stage after `decode` reads.

Layout "frames/2" (N samples; F stored frames; T = clip.frames; (H, W) = clip.px):

| dataset | shape, dtype | meaning |
|---|---|---|
| frames | (F, H, W, 3) uint8 | every source frame some sample needs, once per video, RGB, resized to the encoder input by `io.video.preprocess_frames`; one chunk per frame (filter: `FRAMES_FILTER`) |
| clip_frames | (N, T) int32 | row of `frames` for each context frame of each sample, oldest first, t0 last |
| polygons | (N, 4, 2) float32 | target polygon in pixels of the (augmented) original frame |
| centroids | (N, 2) float32 | polygon centroid (x, y), same pixels |
| frame_size | (N, 2) int32 | original frame (height, width) |
| frame_indices | (N, T) int32 | source frame index of each context frame (after start padding) |
| index/<column> | (N,) | sample_id, event_id, case_id, source, tool, action, split, aug (str); pair, view, t0, onset, first_frame, held (int) |

A sample's clip is `frames[clip_frames[i]]` (T, H, W, 3): overlapping context windows, start
padding and held-over stand-ins for missing frames share one stored frame. `view` 0 is the
un-augmented sample; views >= 1 are augmented copies of a training sample, and `aug` holds the
JSON of the transform that made them ("" for view 0). A view's pixels are not stored: its
`clip_frames` row is its view 0's, and `read_clips` rebuilds it with `augment.apply_view` from
those frames, the `aug` record and `frame_size` (the same deterministic function decode applied
to the same frames, so the same bytes; a view costs T small warps at read time instead of
T * H * W * 3 stored bytes).
`read_clips(path, start, stop)` returns clips (n, T, H, W, 3) uint8, views applied;
`clip_shape(f)` their shape for all N rows.
Attributes: `layout` (`LAYOUT`; a store without it is the old "clips" layout, refused with a
call to re-run decode), `params` (JSON of the sections decode read), `code_version`,
`frames_sha256` (sha256 over the bytes of `frames`, hashed by decode as it writes them, per
video then over the videos), `fingerprint` (sha256 over sample ids, params and `frames_sha256`:
embedding stores copy it so a stale cache, re-decoded pixels included, is detected).

This module owns the layout both ways: the decode stage writes the store through
`SampleBuffer`, `FrameWriter`, `write_index` and `write_attrs` below.

The store holds target *geometry* only. `load_index(path, targets)` makes the heatmaps (at
`targets.px`) and sigmas from the polygons with the `targets` params, so the Gaussian's size is
a training choice: changing it retrains the decoder and re-embeds nothing.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

STR_COLUMNS = ("sample_id", "event_id", "case_id", "source", "tool", "action", "split", "aug")
INT_COLUMNS = ("pair", "view", "t0", "onset", "first_frame")
# Index columns decode writes beyond INT_COLUMNS: `held`, how many of a sample's context frames
# (the target frame included) are held-over stand-ins for missing frames.
EXTRA_INT_COLUMNS = ("held",)
OBJECT_COLUMNS = ("aug",)  # str columns held as object arrays (load_index)
# The store layout this code reads and decode writes (the `layout` attribute).
LAYOUT = "frames/2"
# HDF5 filter of `frames` (h5py `compression`; None: stored raw). lzf and gzip save some bytes
# but write and read far slower than raw chunks, which would cost decode its throughput and every
# embed stage its reads (docs/benchmarks.md, "The frame store's choices").
FRAMES_FILTER = None


class StoreLayoutError(ValueError):
    """A decoded store in another layout than `LAYOUT` (an old store, or an unknown one)."""


def check_layout(f: h5py.File, path) -> None:
    """Refuse a store whose `layout` attribute is not `LAYOUT`, naming the file."""
    got = f.attrs.get("layout")
    got = got.decode() if isinstance(got, bytes) else got
    if got != LAYOUT:
        what = ("the old per-sample `clips` layout" if got is None and "clips" in f
                else f"layout {got!r}" if got is not None else "no `layout` attribute")
        raise StoreLayoutError(f"{path}: decoded store has {what}; this code reads layout "
                               f"{LAYOUT!r}: re-run decode (dvc repro decode)")


def clip_shape(f: h5py.File, path=None) -> tuple:
    """(N, T, H, W, 3): the shape of all the store's clips as `read_clips` returns them."""
    check_layout(f, path or f.filename)
    n, t = f["clip_frames"].shape
    return (int(n), int(t), *(int(d) for d in f["frames"].shape[1:]))


def write_frames(f: h5py.File, frames: np.ndarray, clip_frames: np.ndarray) -> None:
    """Write `frames` (F, H, W, 3) uint8, `clip_frames` (N, T) and the layout attribute into an
    open store (decode streams its frames itself; this is for small stores built in memory)."""
    frames = np.asarray(frames, np.uint8)
    f.create_dataset("frames", data=frames, chunks=(1, *frames.shape[1:]), compression=FRAMES_FILTER)
    f.create_dataset("clip_frames", data=np.asarray(clip_frames, np.int32))
    f.attrs["layout"] = LAYOUT


@dataclass
class SampleIndex:
    """The per-sample table and targets of a decoded store (everything but the clips)."""

    path: str
    columns: dict          # name -> (N,) array (str columns as numpy str arrays; aug as an object array of str)
    heatmaps: np.ndarray | None  # (N, h, w) float32 from the polygons with the targets params (None: made per batch)
    polygons: np.ndarray   # (N, 4, 2) float32
    centroids: np.ndarray  # (N, 2) float32
    sigmas: np.ndarray     # (N,) float32, Gaussian sigma in original-frame pixels
    frame_size: np.ndarray # (N, 2) int32 (H, W)
    frame_indices: np.ndarray  # (N, T) int32
    attrs: dict

    def __len__(self) -> int:
        return len(self.columns["sample_id"])

    def select(self, split: str | None = None, views: bool = True) -> np.ndarray:
        """Row numbers of a split (all splits when None), optionally without augmented views."""
        keep = np.ones(len(self), bool)
        if split is not None:
            keep &= self.columns["split"] == split
        if not views:
            keep &= self.columns["view"] == 0
        return np.flatnonzero(keep)


def fingerprint(sample_ids, params: dict, frames_sha256: str | None = None) -> str:
    """sha256 prefix over the params, the sample ids and (decode's) the stored frames' bytes."""
    h = hashlib.sha256()
    h.update(json.dumps(params, sort_keys=True).encode())
    if frames_sha256 is not None:
        h.update(b"frames:" + frames_sha256.encode() + b"\0")
    for s in sample_ids:
        h.update(str(s).encode() + b"\0")
    return h.hexdigest()[:16]


def load_index(path: str | Path, targets, heatmaps: bool = True) -> SampleIndex:
    """Read the index table, target geometry and attributes (not the clips) of a decoded store,
    and make the heatmaps and sigmas with `targets` (a config.TargetConfig). With `heatmaps`
    False only the sigmas are made (`heatmaps` is None): `batch_heatmaps` makes a batch's."""
    from affordtissue.data.targets import polygon_sigma, sample_targets

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"decoded store not found: {path} (run the decode stage)")
    with h5py.File(path, "r") as f:
        check_layout(f, path)
        cols = {}
        for c in STR_COLUMNS:
            vals = [s.decode() if isinstance(s, bytes) else s for s in f["index"][c][:]]
            # The aug records (JSON, ~550 characters, "" for view 0) stay Python strings: a numpy
            # str array pads every row to the longest (UTF-32), 2.2 kB a sample.
            cols[c] = np.array(vals, dtype=object if c in OBJECT_COLUMNS else str)
        for c in INT_COLUMNS:
            cols[c] = f["index"][c][:].astype(np.int64)
        attrs = {k: (json.loads(v) if k == "params" else v) for k, v in f.attrs.items()}
        polygons, frame_size = f["polygons"][:], f["frame_size"][:]
        centroids, frame_indices = f["centroids"][:], f["frame_indices"][:]
    attrs["targets"] = {k: list(v) if isinstance(v, tuple) else v for k, v in vars(targets).items()}
    if heatmaps:
        maps, sigmas, _ = sample_targets(polygons, frame_size, tuple(targets.px),
                                         targets.sigma_scale, targets.sigma_min_px)
    else:  # the sigmas of sample_targets, without the (N, h, w) maps
        maps = None
        sigmas = np.array([polygon_sigma(p, targets.sigma_scale, targets.sigma_min_px)
                           for p in np.asarray(polygons, np.float64)], np.float32).reshape(len(polygons))
    return SampleIndex(path=str(path), columns=cols, heatmaps=maps, polygons=polygons,
                       centroids=centroids, sigmas=sigmas, frame_size=frame_size,
                       frame_indices=frame_indices, attrs=attrs)


def batch_heatmaps(index: SampleIndex, rows) -> np.ndarray:
    """(n, h, w) float32 target heatmaps of `rows`, made from their polygons with the targets
    params the index was loaded with: bit for bit the rows of load_index's precomputed maps
    (sample_targets makes each row on its own)."""
    from affordtissue.data.targets import sample_targets

    t = index.attrs["targets"]
    rows = np.asarray(rows, np.int64)
    maps, _, _ = sample_targets(index.polygons[rows], index.frame_size[rows], tuple(t["px"]),
                                t["sigma_scale"], t["sigma_min_px"])
    return maps


def _runs(rows: np.ndarray, gap: int = 2) -> list[tuple[int, int]]:
    """[start, stop) ranges covering sorted unique `rows`, merging gaps of <= `gap` rows."""
    cut = np.flatnonzero(np.diff(rows) > gap + 1) + 1
    return [(int(r[0]), int(r[-1]) + 1) for r in np.split(rows, cut)]


def read_clips(path: str | Path, start: int, stop: int) -> np.ndarray:
    """Clips [start, stop) as (n, T, H, W, 3) uint8, augmented views applied.

    The frames the rows use are read as contiguous row ranges of `frames` (one read each), then
    gathered in memory; a view is rebuilt from its frames with `augment.apply_view`.
    """
    from affordtissue.data import augment

    with h5py.File(path, "r") as f:
        n_all, t, h, w, _ = clip_shape(f, path)
        start, stop, _ = slice(start, stop).indices(n_all)
        stop = max(start, stop)
        rows = f["clip_frames"][start:stop]
        if not len(rows):
            return np.zeros((0, t, h, w, 3), np.uint8)
        need = np.unique(rows)
        frames = f["frames"]
        if need[0] < 0 or need[-1] >= len(frames):
            raise StoreLayoutError(f"{path}: clip_frames rows [{start}, {stop}) point at frame "
                                   f"{int(need[0] if need[0] < 0 else need[-1])}, outside frames "
                                   f"(0..{len(frames) - 1}): damaged store, re-run decode")
        runs = _runs(need)
        got = np.concatenate([np.arange(a, b) for a, b in runs])          # frame row of each buf row
        buf = np.empty((len(got), h, w, 3), np.uint8)
        k = 0
        for a, b in runs:                                                 # one read per range
            frames.read_direct(buf, np.s_[a:b], np.s_[k:k + b - a])
            k += b - a
        out = buf[np.searchsorted(got, rows)]                             # (n, T, H, W, 3)
        views = f["index/view"][start:stop]
        if (views > 0).any():
            augs, sizes = f["index/aug"][start:stop], f["frame_size"][start:stop]
            for j in np.flatnonzero(views > 0):
                a = augs[j].decode() if isinstance(augs[j], bytes) else augs[j]
                try:
                    rec = json.loads(a)
                except ValueError as e:
                    raise StoreLayoutError(f"{path}: row {start + j}: view {int(views[j])} has an "
                                           f"unreadable aug record ({e}): re-run decode") from None
                size = (int(sizes[j][0]), int(sizes[j][1]))
                out[j] = augment.apply_view(out[j], np.zeros((1, 2)), rec, frame_size=size)[0]
        return out


# ---- the writer (the decode stage fills the store through these) ----


class SampleBuffer:
    """The temporary HDF5 file being filled: frames on disk, small per-row arrays in memory."""

    def __init__(self, path: Path, n: int, clip_frames: int, clip_size: tuple):
        self.path = path
        self.f = h5py.File(path, "w", track_order=True)
        h, w = clip_size
        self.frames = self.f.create_dataset(
            "frames", shape=(0, h, w, 3), maxshape=(None, h, w, 3), dtype=np.uint8,
            chunks=(1, h, w, 3), compression=FRAMES_FILTER)
        self.n_frames = 0                   # rows of `frames` written (the dataset's length)
        self.clip_frames = np.full((n, clip_frames), -1, np.int32)
        self.polygons = np.zeros((n, 4, 2), np.float32)
        self.centroids = np.zeros((n, 2), np.float32)
        self.frame_size = np.zeros((n, 2), np.int32)
        self.aug = [""] * n
        self.held = np.zeros(n, np.int64)   # held-over stand-ins among each sample's frames
        self.padded = np.zeros(n, np.int64)  # start-padded frames of each sample (Row.padded)
        self.written = np.zeros(n, bool)
        self.rolled_back = False            # a video failed after writing frames (see compact_frames)
        self.last_sha256 = ""               # sha256 of the frames the last decoded video wrote

    def truncate(self, n_frames: int) -> None:
        """Drop the frames written after the first `n_frames` (a video that failed mid-pass)."""
        if self.n_frames != n_frames:
            self.frames.resize(n_frames, axis=0)
            self.n_frames = n_frames
            self.rolled_back = True


class FrameWriter:
    """Writes consecutive rows of `frames`, one chunk each: raw chunks go to the file as they
    are (H5Dwrite_chunk: no selection, no copy; the same file bytes as a dataset write)."""

    def __init__(self, ds, start: int):
        self.ds, self.row = ds, start
        self.raw = ds.compression is None and ds.chunks == (1, *ds.shape[1:])
        self.sha256 = hashlib.sha256()  # the bytes written, in order (samples' frames_sha256)

    def add(self, frame: np.ndarray) -> None:
        frame = np.ascontiguousarray(frame, np.uint8)
        self.sha256.update(frame.data)
        if self.raw:
            self.ds.id.write_direct_chunk((self.row, 0, 0, 0), frame)
        else:
            self.ds[self.row] = frame
        self.row += 1


def write_index(f: h5py.File, rows: list, keep: np.ndarray, store: SampleBuffer) -> None:
    """The index columns and per-sample arrays of the kept `rows` (decode's planned rows)."""
    kept = [r for r, k in zip(rows, keep) if k]
    cols = {
        "sample_id": [r.sample_id for r in kept], "event_id": [r.event.event_id for r in kept],
        "case_id": [r.event.case_id for r in kept], "source": [r.event.source for r in kept],
        "tool": [r.event.tool for r in kept], "action": [r.event.action for r in kept],
        "split": [r.split for r in kept], "aug": [a for a, k in zip(store.aug, keep) if k],
        "pair": [r.event.pair for r in kept], "view": [r.view for r in kept],
        "t0": [r.t0 for r in kept], "onset": [r.event.onset_frame for r in kept],
        "first_frame": [r.event.first_frame for r in kept],
        "held": store.held[keep],
    }
    g = f.create_group("index")
    for c in STR_COLUMNS:
        g.create_dataset(c, data=np.array(cols[c], dtype=object), dtype=h5py.string_dtype())
    for c in (*INT_COLUMNS, *(c for c in EXTRA_INT_COLUMNS if c not in INT_COLUMNS)):
        g.create_dataset(c, data=np.array(cols[c], dtype=np.int64))
    f.create_dataset("polygons", data=store.polygons[keep])
    f.create_dataset("centroids", data=store.centroids[keep])
    f.create_dataset("frame_size", data=store.frame_size[keep])
    f.create_dataset("frame_indices", data=np.array([r.frames for r in kept], np.int32))
    f.create_dataset("clip_frames", data=store.clip_frames[keep])


def compact_frames(store: SampleBuffer, path: Path) -> h5py.File:
    """A new file at `path` holding the store's frames (a video that failed mid-pass had its
    frames dropped from `frames`; the copy leaves behind the file space they took)."""
    dst = h5py.File(path, "w", track_order=True)
    store.f.copy(store.frames, dst, name="frames")
    return dst


def write_attrs(f: h5py.File, params: dict, sample_ids: list, manifest: str, counts: dict,
                skipped: list, bad_videos: dict, videos: dict, event_fps: dict, frames_sha256: str,
                code_version: str) -> None:
    import cv2

    f.attrs["layout"] = LAYOUT
    f.attrs["params"] = json.dumps(params, sort_keys=True)
    f.attrs["code_version"] = code_version
    f.attrs["frames_sha256"] = frames_sha256
    f.attrs["fingerprint"] = fingerprint(sample_ids, params, frames_sha256)
    f.attrs["manifest"] = manifest
    f.attrs["preprocessing"] = ("RGB uint8 frames, each needed source frame once: "
                                "io.video.preprocess_frames (cv2.INTER_AREA) to clip.px; a sample is its "
                                "clip_frames rows, an augmented view rebuilt from them by augment.apply_view "
                                "at read time; targets are geometry only (polygon, centroid, frame size): "
                                "heatmaps are made from them at load time with the targets params")
    f.attrs["opencv"] = cv2.__version__
    f.attrs["counts"] = json.dumps(counts, sort_keys=True)
    f.attrs["skipped"] = json.dumps(skipped + [
        {"video": v, "reason": "bad_video", "detail": b["detail"], "events": b["events"]}
        for v, b in bad_videos.items()], sort_keys=True)
    # Per decoded video (its path as the manifest writes it): the real frames, decoded once.
    f.attrs["videos"] = json.dumps(videos, sort_keys=True)
    # The time base of the context (clip.stride counts frames at this rate): per event.
    f.attrs["event_fps"] = json.dumps(event_fps, sort_keys=True)
