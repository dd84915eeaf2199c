"""The decoded-sample store: one HDF5 file that every stage after `decode` reads.

Layout (N samples; T = clip.frames; (H, W) = clip.size; (h, w) = targets.size):

| dataset | shape, dtype | meaning |
|---|---|---|
| clips | (N, T, H, W, 3) uint8 | RGB context frames ending at t0, resized to the encoder input |
| polygons | (N, 4, 2) float32 | target polygon in pixels of the (augmented) original frame |
| centroids | (N, 2) float32 | polygon centroid (x, y), same pixels |
| frame_size | (N, 2) int32 | original frame (height, width) |
| frame_indices | (N, T) int32 | source frame index of each context frame (after start padding) |
| index/<column> | (N,) | sample_id, event_id, case_id, source, tool, action, split, aug (str); pair, view, t0, onset, first_frame (int) |

`view` 0 is the un-augmented sample; views >= 1 are augmented copies of a training sample,
and `aug` holds the JSON of the transform that made them ("" for view 0).
Attributes: `params` (JSON of the sections decode read), `code_version`, `fingerprint`
(sha256 over sample ids and params: embedding stores copy it so a stale cache is detected).

The store holds target *geometry* only. `load_index(path, targets)` makes the heatmaps (at
`targets.size`) and sigmas from the polygons with the `targets` params, so the Gaussian's size is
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


@dataclass
class SampleIndex:
    """The per-sample table and targets of a decoded store (everything but the clips)."""

    path: str
    columns: dict          # name -> (N,) array (str columns as numpy str arrays)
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


def fingerprint(sample_ids, params: dict) -> str:
    h = hashlib.sha256()
    h.update(json.dumps(params, sort_keys=True).encode())
    for s in sample_ids:
        h.update(str(s).encode() + b"\0")
    return h.hexdigest()[:16]


def load_index(path: str | Path, targets, heatmaps: bool = True) -> SampleIndex:
    """Read the index table, target geometry and attributes (not the clips) of a decoded store,
    and make the heatmaps and sigmas with `targets` (a config.TargetConfig). With `heatmaps`
    False only the sigmas are made (`heatmaps` is None): `batch_heatmaps` makes a batch's."""
    from .targets import polygon_sigma, sample_targets

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"decoded store not found: {path} (run the decode stage)")
    with h5py.File(path, "r") as f:
        cols = {}
        for c in STR_COLUMNS:
            cols[c] = np.array([s.decode() if isinstance(s, bytes) else s for s in f["index"][c][:]], dtype=str)
        for c in INT_COLUMNS:
            cols[c] = f["index"][c][:].astype(np.int64)
        attrs = {k: (json.loads(v) if k == "params" else v) for k, v in f.attrs.items()}
        polygons, frame_size = f["polygons"][:], f["frame_size"][:]
        centroids, frame_indices = f["centroids"][:], f["frame_indices"][:]
    attrs["targets"] = {k: list(v) if isinstance(v, tuple) else v for k, v in vars(targets).items()}
    if heatmaps:
        maps, sigmas, _ = sample_targets(polygons, frame_size, tuple(targets.size),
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
    from .targets import sample_targets

    t = index.attrs["targets"]
    rows = np.asarray(rows, np.int64)
    maps, _, _ = sample_targets(index.polygons[rows], index.frame_size[rows], tuple(t["size"]),
                                t["sigma_scale"], t["sigma_min_px"])
    return maps


def read_clips(path: str | Path, start: int, stop: int) -> np.ndarray:
    """Clips [start, stop) as (n, T, H, W, 3) uint8: one sequential block read."""
    with h5py.File(path, "r") as f:
        return f["clips"][start:stop]
