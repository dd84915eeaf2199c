"""Zarr v3 embedding stores written once by the embed stages and read by training and evaluation.

Video store (`<name>.zarr`, N decoded samples; one group):

| array | shape, dtype | chunks / shards |
|---|---|---|
| stage{k} | (N, C_k, h_k, w_k) float16 | chunk (1, C, h, w) inside shards of `shard_rows` rows (one file each) |
| written | (N,) bool | one chunk per shard block: True once that row's features are stored |

Text store: `embeddings` (P, D) float32, one chunk; attrs `prompts` and `keys`
("<action>-<tool>|<variant>", row order of encoders.text.prompt_row).

Both record in their attributes the encoder, weights (+ sha256), revision, preprocessing, dtype,
code_version and `complete` (true only after every row is written); video stores add stages,
clip frames/stride/size, context and the decoded store's `fingerprint`. Chunk keys are flat
(`c.0.0.0.0`, not nested folders) and rows are sharded, so a thousand samples are a handful of
files per array (docs/design.md section 3: DVC hashes every file).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

FLAT_KEYS = {"name": "default", "separator": "."}
DEFAULT_SHARD_ROWS = 128
READ_BLOCK_BYTES = 256 << 20  # readers load this much per zarr call
# Attributes that say how far a build got, not what it holds: resuming ignores them.
PROGRESS_ATTRS = ("complete",)


class StoreMismatch(ValueError):
    """A store was built from other inputs or settings than the caller expects."""


class StoreIncomplete(StoreMismatch):
    """A store whose build did not finish (rows unwritten or `complete` false)."""


def jsonable(value):
    """Attributes as Zarr stores them (tuples become lists), so stored and expected compare."""
    return json.loads(json.dumps(value, default=lambda o: o.tolist() if hasattr(o, "tolist") else list(o)))


def partial_path(path: str | Path) -> Path:
    """Where a store is built before it is renamed into place: `<path>.partial`."""
    path = Path(path)
    return path.with_name(path.name + ".partial")


def mismatches(stored: dict, expect: dict) -> list[str]:
    """One 'key: stored X, expected Y' line per key of `expect` whose stored value differs."""
    out = []
    for key, want in jsonable(expect).items():
        if key not in stored:
            out.append(f"{key}: not stored, expected {want!r}")
        elif jsonable(stored[key]) != want:
            out.append(f"{key}: stored {stored[key]!r}, expected {want!r}")
    return out


def read_attrs(path: str | Path) -> dict | None:
    """A store's attributes, or None when there is no readable store at `path`."""
    try:
        return dict(zarr.open_group(str(path), mode="r").attrs)
    except (FileNotFoundError, zarr.errors.GroupNotFoundError, zarr.errors.NodeTypeValidationError):
        return None


def _open(kind: str, path: Path, expect: dict | None):
    if not Path(path).exists():
        raise FileNotFoundError(f"{kind} store not found: {path} (run the embed_{kind} stage)")
    g = zarr.open_group(str(path), mode="r")
    attrs = dict(g.attrs)
    bad = mismatches(attrs, expect or {})
    if bad:
        raise StoreMismatch(f"{kind} store {path} does not match what this run expects (re-run "
                            f"embed_{kind} with the current params):\n  " + "\n  ".join(bad))
    return g, attrs


def _check_complete(kind: str, path: Path, attrs: dict, written: np.ndarray | None = None) -> None:
    done = int(written.sum()) if written is not None else None
    if not attrs.get("complete", False) or (written is not None and done != len(written)):
        rows = f"{done}/{len(written)} rows written, " if written is not None else ""
        raise StoreIncomplete(f"{kind} store {path} is incomplete ({rows}complete={attrs.get('complete')!r}): "
                              f"its build stopped early; re-run embed_{kind} to resume it")


def open_video_store(path: str | Path, expect: dict | None = None, stages=None):
    """([stage arrays (N, C, h, w) float16, finest first], attrs); StoreMismatch if an attribute in
    `expect` differs, StoreIncomplete if any row is unwritten. `stages` picks a subset."""
    path = Path(path)
    g, attrs = _open("video", path, expect)
    _check_complete("video", path, attrs, g["written"][:])
    want = [int(s) for s in (attrs["stages"] if stages is None else stages)]
    missing = [s for s in want if s not in attrs["stages"]]
    if missing:
        raise StoreMismatch(f"video store {path} has stages {attrs['stages']}, not {missing}")
    feats = []
    for s in want:
        a = g[f"stage{s}"]
        out = np.empty(a.shape, np.float16)
        row_bytes = max(1, int(np.prod(a.shape[1:])) * 2)
        shard = (a.shards or a.chunks)[0]
        block = max(shard, READ_BLOCK_BYTES // row_bytes // shard * shard)  # whole shards per read
        for i in range(0, a.shape[0], block):
            out[i:i + block] = a[i:i + block]
        feats.append(out)
    return feats, attrs


def open_text_store(path: str | Path, expect: dict | None = None):
    """((P, D) float32 embeddings, attrs) with the same refusals as open_video_store."""
    path = Path(path)
    g, attrs = _open("text", path, expect)
    _check_complete("text", path, attrs)
    return np.asarray(g["embeddings"][:], np.float32), attrs


def create_video_store(path: str | Path, n: int, shapes: dict, attrs: dict,
                       shard_rows: int = DEFAULT_SHARD_ROWS) -> zarr.Group:
    """A fresh, empty video store: arrays `stage{k}` of (n, *shapes[k]) and an all-false mask."""
    g = zarr.open_group(str(path), mode="w", zarr_format=3)
    rows = max(1, min(shard_rows, n))
    for name, shape in shapes.items():
        shape = tuple(int(d) for d in shape)
        g.create_array(name, shape=(n, *shape), dtype="float16", chunks=(1, *shape),
                       shards=(rows, *shape), compressors=ZstdCodec(level=3),
                       chunk_key_encoding=FLAT_KEYS, fill_value=0)
    # One mask chunk per shard block: writers of disjoint blocks touch disjoint files.
    g.create_array("written", shape=(n,), dtype="bool", chunks=(rows,),
                   chunk_key_encoding=FLAT_KEYS, fill_value=False)
    g.attrs.update(jsonable({**attrs, "n": n, "shard_rows": rows, "complete": False}))
    return g


def write_text_store(path: str | Path, embeddings: np.ndarray, attrs: dict) -> None:
    """Write a text store at `<path>.partial`, mark it complete, then rename it into place."""
    work = partial_path(path)
    if work.exists():
        shutil.rmtree(work)
    g = zarr.open_group(str(work), mode="w", zarr_format=3)
    emb = np.asarray(embeddings, np.float32)
    g.create_array("embeddings", shape=emb.shape, dtype="float32", chunks=emb.shape,
                   chunk_key_encoding=FLAT_KEYS, compressors=ZstdCodec(level=3), fill_value=0)
    g["embeddings"][:] = emb
    g.attrs.update(jsonable({**attrs, "complete": True}))  # after the data: a crash leaves no "complete"
    move_into_place(work, path)


def move_into_place(work: Path, path: str | Path) -> None:
    """Replace `path` by the finished store at `work`."""
    path = Path(path)
    if path.exists():
        shutil.rmtree(path)
    work.rename(path)
