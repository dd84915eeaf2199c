"""Zarr v3 embedding stores written once by the embed stages and read by training and evaluation.

Video store (`<name>.zarr`, N decoded samples; one group):

| array | shape, dtype | chunks / shards | files |
|---|---|---|---|
| stage{k} | (N, C_k, h_k, w_k) float16 | chunk (1, C, h, w) inside shards of `shard_rows` rows | `stage{k}/c.<b>.0.0.0`, one per block b |
| written | (N,) bool | one chunk per shard block: True once that row's features are stored | `written/c.<b>` |

Text store: `embeddings` (P, D) float32, one chunk (`embeddings/c.0.0`); attrs `prompts` and
`keys` ("<action>-<tool>|<variant>", row order of data.prompts.prompt_row).

Both record in their attributes the encoder, weights (+ sha256), revision, preprocessing, dtype,
code_version and `complete` (true only after every row is written); video stores add stages,
clip frames/stride/size, context and the decoded store's `fingerprint`. Chunk keys are flat
(`c.0.0.0.0`, not nested folders) and rows are sharded, so a thousand samples are a handful of
files per array (docs/design.md section 3: DVC hashes every file).

Verified stores (a missing chunk would otherwise read back as the fill value, zeros). Two
more attributes, laid out when the store is created, in a fixed key order:

| attribute | holds |
|---|---|
| `sha256` | every file but the group's `zarr.json` (relative path: `stage2/zarr.json`, `stage2/c.3.0.0.0`, `written/c.3`, `embeddings/c.0.0`) -> the sha256 of its bytes when written; `"absent"` where Zarr stored no file (all fill value); null while its block is not written yet |
| `attrs_sha256` | the sha256 of the other attributes as canonical JSON, but `sha256` and `complete` (the two that change during a build) |

Block records (race-free, so several ranks can build one store). While a video store is being
built at `<out>.partial`, its `sha256` attribute holds the metadata entries and null for every
block, and the group `zarr.json` is written only twice, by one process: when the store is laid
out and when it is finished. A block's entries (one per array) go instead into one small record
file in the sidecar folder `<out>.partial.blocks/`, `block-<b>.json` = {"block", "rows",
"files": {relative file: sha256}, "world", "rank"}, written atomically (a temporary file renamed)
right after its features and its `written` flags, by the one process that wrote the block: no
two writers ever touch the same file. Finishing verifies every block against its record, merges
the records into `sha256` in one attribute write with `complete` true, removes the sidecar and
renames the store into place, so a build by any number of processes, resumed or repaired or
not, ends with the same bytes as a clean one-process build. store_damage reads the sidecar of a
store being built, so a partial store's written blocks are checked as well.

What is checked: open_video_store / open_text_store parse the group `zarr.json`, compare the
attributes with `attrs_sha256`, then check the `zarr.json` and every recorded shard/chunk file
of each array they read against `sha256` (the bytes the reader loads anyway, once per open,
per file), before decoding anything; they never write. A missing, truncated or altered file, a
file where none was written, a missing or unreadable `zarr.json` or altered attributes raise
StoreDamaged (a StoreMismatch, so a ValueError; `.damage` lists a Damage per file), e.g.

    video store data/embeddings/video_swin3d_t_clip.zarr is damaged: its files differ from the
    checksums recorded when they were written:
      stage2 rows 128..255: stage2/c.1.0.0.0 is missing
    re-run the embed_video stage (affordtissue embed-video --encoder swin3d_t --context clip
    --out data/embeddings/video_swin3d_t_clip.zarr), which rebuilds the damaged blocks only

(store_build.plan_build verifies a complete store before "nothing to do" and rebuilds only the
damaged blocks; damaged group metadata or attributes rebuild the whole store, and a text
store, one chunk, is always rebuilt whole). A store without these attributes (built before
them) is a StoreMismatch: rebuild it.

Why one module: the store format (layout, checksums, block records, verification, opening) is
one contract shared by the readers and the builder (store_build.py); split, it would have
several homes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from affordtissue.data.compat import differences, jsonable

log = logging.getLogger(__name__)

FLAT_KEYS = {"name": "default", "separator": "."}
DEFAULT_SHARD_ROWS = 128
READ_BLOCK_BYTES = 256 << 20  # readers load this much per zarr call
# Attributes that say how far a build got, not what it holds: resuming ignores them.
PROGRESS_ATTRS = ("complete",)
CHECKSUMS = "sha256"   # attribute: {relative file: sha256 hex | ABSENT | None (not written yet)}
ABSENT = "absent"
META = "zarr.json"
ATTRS_DIGEST = "attrs_sha256"  # sha256 of the attributes but itself, CHECKSUMS and PROGRESS_ATTRS
RECORDS_SUFFIX = ".blocks"     # `<out>.partial.blocks/`: one record file per written block
_RECORD_NAME = re.compile(r"block-(\d+)\.json")


class StoreMismatch(ValueError):
    """A store was built from other inputs or settings than the caller expects."""


class StoreIncomplete(StoreMismatch):
    """A store whose build did not finish (rows unwritten or `complete` false)."""


@dataclass(frozen=True)
class Damage:
    """One damaged file of a store: `file` relative to the store; rows [start, stop) of `array`
    (None for metadata); `problem` in words."""

    array: str
    file: str
    problem: str
    start: int | None = None
    stop: int | None = None

    def __str__(self) -> str:
        rows = f" rows {self.start}..{self.stop - 1}" if self.start is not None else " metadata"
        return f"{self.array or 'group'}{rows}: {self.file} {self.problem}"


class StoreWriteFailed(OSError):
    """Writing a store failed (a full disk, a read-only or vanished folder): what was written and
    recorded before is kept, and a re-run resumes there. `errno` is the underlying error's."""


class StoreDamaged(StoreMismatch):
    """A store's files differ from the checksums recorded when they were written (or are missing)."""

    def __init__(self, message: str, path: Path, damage: list[Damage]):
        super().__init__(message)
        self.path, self.damage = Path(path), list(damage)


def partial_path(path: str | Path) -> Path:
    """Where a store is built before it is renamed into place: `<path>.partial`."""
    path = Path(path)
    return path.with_name(path.name + ".partial")


def read_attrs(path: str | Path) -> dict | None:
    """A store's attributes, or None when there is no readable store at `path`."""
    try:
        return dict(zarr.open_group(str(path), mode="r").attrs)
    except (OSError, ValueError, KeyError, zarr.errors.BaseZarrError):
        return None


# ---- checksums ----

def file_digest(path: Path) -> str:
    """sha256 hex of a file's bytes, or ABSENT when there is no file."""
    try:
        with open(path, "rb") as f:
            return hashlib.file_digest(f, "sha256").hexdigest()
    except FileNotFoundError:
        return ABSENT


def attrs_digest(attrs: dict) -> str:
    """sha256 of a store's attributes other than ATTRS_DIGEST, CHECKSUMS and PROGRESS_ATTRS (the
    ones that change during a build), as canonical JSON."""
    fixed = {k: v for k, v in jsonable(attrs).items() if k not in (ATTRS_DIGEST, CHECKSUMS, *PROGRESS_ATTRS)}
    return hashlib.sha256(json.dumps(fixed, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def sealed(attrs: dict) -> dict:
    """`attrs` as stored, with their ATTRS_DIGEST."""
    out = jsonable(attrs)
    out[ATTRS_DIGEST] = attrs_digest(out)
    return out


def block_files(array: zarr.Array, name: str) -> list[str]:
    """The storage files of `array` (metadata first, then one per block of rows), relative to the
    group: every array here is chunked (or sharded) along rows only."""
    rows = (array.shards or array.chunks)[0]
    nblocks = -(-array.shape[0] // rows) if array.shape[0] else 0
    tail = (0,) * (array.ndim - 1)
    return [f"{name}/{META}"] + [f"{name}/{array.metadata.encode_chunk_key((b, *tail))}" for b in range(nblocks)]


def checksum_layout(group: zarr.Group, root: Path, names) -> dict:
    """The CHECKSUMS attribute of a new store at `root`: metadata recorded now, blocks not written yet."""
    out = {}
    for name in names:
        for rel in block_files(group[name], name):
            out[rel] = file_digest(root / rel) if rel.endswith("/" + META) else None
    return out


def records_path(work: str | Path) -> Path:
    """The sidecar folder of block records of the store being built at `work`: `<work>.blocks`."""
    work = Path(work)
    return work.with_name(work.name + RECORDS_SUFFIX)


def block_entries(group: zarr.Group, names, block: int) -> list[str]:
    """The files of block `block` of arrays `names`, relative to the group."""
    return [block_files(group[name], name)[1 + block] for name in names]


def block_record_path(records: Path, block: int) -> Path:
    """The record file of block `block` in sidecar folder `records`."""
    return records / f"block-{block:06d}.json"


def write_block_record(records: Path, block: int, rows: tuple[int, int], files: dict, world: int | None = 1,
                       rank: int = 0) -> Path:
    """Write block `block`'s record atomically (a temporary file in `records`, flushed, then
    renamed): a crash leaves the old state or the whole record, never a part of one. `world`
    and `rank` say which run wrote the block (world None: taken over from the attributes of a
    store that was complete)."""
    records.mkdir(parents=True, exist_ok=True)
    path = block_record_path(records, block)
    tmp = records / f".{path.name}.tmp-{os.getpid()}"
    body = {"block": int(block), "rows": [int(rows[0]), int(rows[1])], "files": dict(files),
            "world": None if world is None else int(world), "rank": int(rank)}
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(json.dumps(body, sort_keys=True, indent=1) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def record_block(group: zarr.Group, root: Path, block: int, names, world: int = 1, rank: int = 0) -> dict:
    """Record the checksums of block `block` of arrays `names` of the store being built at `root`
    (one record file in its sidecar folder; the group's attributes are not written); the record."""
    files = {rel: file_digest(root / rel) for rel in block_entries(group, names, block)}
    rows = int(group.attrs["shard_rows"])
    span = (block * rows, min(int(group.attrs["n"]), (block + 1) * rows))
    write_block_record(records_path(root), block, span, files, world, rank)
    return files


def read_block_records(records: Path) -> dict[int, dict]:
    """{block: record} of the record files in `records` ({} when there is none). A record that
    cannot be read or does not name its block is left out, with a warning: its block is rebuilt."""
    out = {}
    if not records.is_dir():
        return out
    for path in sorted(records.iterdir()):
        m = _RECORD_NAME.fullmatch(path.name)
        if not m:
            continue
        try:
            rec = json.loads(path.read_text(encoding="utf-8"))
            ok = (isinstance(rec, dict) and rec.get("block") == int(m.group(1)) and isinstance(rec.get("files"), dict)
                  and all(isinstance(k, str) and isinstance(v, str) for k, v in rec["files"].items()))
        except (OSError, ValueError) as err:
            ok, rec = False, err
        if not ok:
            log.warning("block record %s is unreadable or malformed (%s); its block will be rebuilt", path,
                        str(rec)[:200])
            continue
        out[int(m.group(1))] = rec
    return out


def with_records(sums: dict, records: dict[int, dict]) -> dict:
    """The CHECKSUMS mapping `sums` (layout order kept) with the files of `records` filled in."""
    out = dict(sums)
    for rec in records.values():
        for rel, digest in rec["files"].items():
            if rel in out:
                out[rel] = digest
    return out


def _block_rows(meta: dict, rel: str) -> tuple[int, int]:
    """Rows [start, stop) of the block stored in file `rel` (`<array>/c.<b>...`)."""
    n = int(meta["shape"][0])
    rows = int(meta["chunk_grid"]["configuration"]["chunk_shape"][0])
    b = int(rel.split("/", 1)[1].split(".")[1])
    return b * rows, min(n, (b + 1) * rows)


def file_problem(recorded: str | None, found: str) -> str | None:
    """What is wrong with a file whose recorded sha256 is `recorded` and found `found` (None: nothing)."""
    if recorded is None or recorded == found:
        return None
    if found == ABSENT:
        return "is missing"
    if recorded == ABSENT:
        return "exists, but none was written (no file was stored for this block)"
    return f"has changed since it was written (sha256 {found[:12]}, recorded {recorded[:12]}: truncated or altered)"


def _read_meta(path: Path, rel: str, kind: str, what: str) -> dict:
    """The JSON of metadata file `rel`; StoreDamaged naming it when it is missing or unreadable."""
    f = path / rel
    try:
        meta = json.loads(f.read_bytes())
        if not isinstance(meta, dict) or meta.get("zarr_format") != 3:
            raise ValueError("not Zarr v3 metadata")
        return meta
    except FileNotFoundError:
        problem = "is missing"
    except (OSError, ValueError) as err:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        problem = f"is unreadable ({err})"
    array = "" if rel == META else rel.split("/", 1)[0]
    raise _damaged(kind, path, [Damage(array, rel, f"({what}) {problem}")], {})


def fix_hint(kind: str, path: Path, attrs: dict, whole: bool = False) -> str:
    """What to run to repair a damaged store."""
    if kind == "video":
        flags = "".join(f" --{k} {attrs[v]}" for k, v in (("encoder", "encoder"), ("context", "context")) if v in attrs)
        what = "which rebuilds the store" if whole else "which rebuilds the damaged blocks only"
        return f"re-run the embed_video stage (affordtissue embed-video{flags} --out {path}), {what}"
    flags = f" --encoder {attrs['encoder']}" if "encoder" in attrs else ""
    return f"re-run the embed_text stage (affordtissue embed-text{flags} --out {path}), which rebuilds it"


def _damaged(kind: str, path: Path, damage: list[Damage], attrs: dict) -> StoreDamaged:
    whole = any(d.file == META for d in damage) or not attrs
    lines = "\n  ".join(str(d) for d in damage)
    return StoreDamaged(f"{kind} store {path} is damaged: its files differ from the checksums recorded "
                        f"when they were written:\n  {lines}\n{fix_hint(kind, path, attrs, whole)}", path, damage)


def store_damage(path: str | Path, names=None, kind: str = "video") -> list[Damage]:
    """Every damaged file of arrays `names` (default: every array recorded) of the store at `path`:
    metadata missing, unreadable or changed, and recorded blocks whose bytes differ (recorded in
    the attributes, or, for a store being built, in its sidecar block records). Blocks not
    recorded yet (a build in progress) are not damage. Reads only. StoreDamaged when the group
    metadata itself is unreadable; StoreMismatch when the store records no checksums."""
    path = Path(path)
    attrs = _read_meta(path, META, kind, "group metadata").get("attributes", {})
    sums = attrs.get(CHECKSUMS)
    if not isinstance(sums, dict) or ATTRS_DIGEST not in attrs:
        raise StoreMismatch(f"{kind} store {path} records no checksums (built before verified stores, code "
                            f"version {attrs.get('code_version')!r}): {fix_hint(kind, path, attrs, True)}")
    sums = with_records(sums, read_block_records(records_path(path)))  # a store being built
    found = attrs_digest(attrs)
    if found != attrs[ATTRS_DIGEST]:
        return [Damage("", META, f"(group attributes) have changed since the store was created "
                                 f"({ATTRS_DIGEST} {found[:12]}, recorded {str(attrs[ATTRS_DIGEST])[:12]})")]
    if names is None:
        names = list(dict.fromkeys(rel.split("/", 1)[0] for rel in sums))
    damage = []
    for name in names:
        rel = f"{name}/{META}"
        if rel not in sums:
            raise StoreMismatch(f"{kind} store {path} records no array {name!r} (has "
                                f"{sorted({r.split('/', 1)[0] for r in sums})})")
        try:
            meta = _read_meta(path, rel, kind, "array metadata")
        except StoreDamaged as err:
            damage += err.damage
            continue
        problem = file_problem(sums[rel], file_digest(path / rel))
        if problem:
            damage.append(Damage(name, rel, f"(array metadata) {problem}"))
            continue
        for key, recorded in sums.items():
            if key.startswith(name + "/") and key != rel:
                problem = file_problem(recorded, file_digest(path / key))
                if problem:
                    damage.append(Damage(name, key, problem, *_block_rows(meta, key)))
    return damage


def unrecorded_blocks(attrs: dict, names) -> int:
    """How many file entries of arrays `names` are still null (blocks not written yet)."""
    sums = attrs.get(CHECKSUMS) or {}
    return sum(v is None for k, v in sums.items() if k.split("/", 1)[0] in names)


# ---- readers ----

def _open(kind: str, path: Path, expect: dict | None):
    if not Path(path).exists():
        raise FileNotFoundError(f"{kind} store not found: {path} (run the embed_{kind} stage)")
    _read_meta(path, META, kind, "group metadata")  # a named StoreDamaged, not zarr's error
    try:
        g = zarr.open_group(str(path), mode="r")
        attrs = dict(g.attrs)
    except (OSError, ValueError, KeyError, zarr.errors.BaseZarrError) as err:
        raise _damaged(kind, path, [Damage("", META, f"(group metadata) is unreadable ({err})")], {}) from err
    bad = differences(attrs, expect or {})
    if bad:
        raise StoreMismatch(f"{kind} store {path} does not match what this run expects (re-run "
                            f"embed_{kind} with the current params):\n  " + "\n  ".join(bad))
    return g, attrs


def _verify(kind: str, path: Path, attrs: dict, names) -> None:
    damage = store_damage(path, names, kind)
    if damage:
        raise _damaged(kind, path, damage, attrs)


def _check_complete(kind: str, path: Path, attrs: dict, written: np.ndarray | None = None, names=()) -> None:
    done = int(written.sum()) if written is not None else None
    pending = unrecorded_blocks(attrs, names)
    if not attrs.get("complete", False) or pending or (written is not None and done != len(written)):
        rows = f"{done}/{len(written)} rows written, " if written is not None else ""
        raise StoreIncomplete(f"{kind} store {path} is incomplete ({rows}complete={attrs.get('complete')!r}"
                              f"{f', {pending} block files unrecorded' if pending else ''}): "
                              f"its build stopped early; re-run embed_{kind} to resume it")


def open_video_arrays(path: str | Path, expect: dict | None = None, stages=None):
    """([stage zarr arrays (N, C, h, w) float16, finest first], attrs), verified but not read: the
    refusals of open_video_store, for a reader that streams the rows itself (`cache`)."""
    path = Path(path)
    g, attrs = _open("video", path, expect)
    want = [int(s) for s in (attrs["stages"] if stages is None else stages)]
    missing = [s for s in want if s not in attrs["stages"]]
    if missing:
        raise StoreMismatch(f"video store {path} has stages {attrs['stages']}, not {missing}")
    names = ["written", *(f"stage{s}" for s in want)]
    _verify("video", path, attrs, names)
    _check_complete("video", path, attrs, g["written"][:], names)
    return [g[f"stage{s}"] for s in want], attrs


def read_video_arrays(arrays) -> list[np.ndarray]:
    """Every row of each array of open_video_arrays, as float16 numpy, in whole-shard block reads."""
    feats = []
    for a in arrays:
        out = np.empty(a.shape, np.float16)
        row_bytes = max(1, int(np.prod(a.shape[1:])) * 2)
        shard = (a.shards or a.chunks)[0]
        block = max(shard, READ_BLOCK_BYTES // row_bytes // shard * shard)  # whole shards per read
        for i in range(0, a.shape[0], block):
            out[i:i + block] = a[i:i + block]
        feats.append(out)
    return feats


def open_video_store(path: str | Path, expect: dict | None = None, stages=None):
    """([stage arrays (N, C, h, w) float16, finest first], attrs); StoreMismatch if an attribute in
    `expect` differs, StoreDamaged if a file of the arrays read differs from its recorded checksum
    (module docstring), StoreIncomplete if any row is unwritten. `stages` picks a subset. Reads only."""
    arrays, attrs = open_video_arrays(path, expect, stages)
    return read_video_arrays(arrays), attrs


def open_text_store(path: str | Path, expect: dict | None = None):
    """((P, D) float32 embeddings, attrs) with the same refusals as open_video_store."""
    path = Path(path)
    g, attrs = _open("text", path, expect)
    _verify("text", path, attrs, ["embeddings"])
    _check_complete("text", path, attrs, names=["embeddings"])
    return np.asarray(g["embeddings"][:], np.float32), attrs


# ---- writers ----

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
    sums = checksum_layout(g, Path(path), [*shapes, "written"])
    g.attrs.update(sealed({**attrs, "n": n, "shard_rows": rows, "complete": False, CHECKSUMS: sums}))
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
    sums = {rel: file_digest(work / rel) for rel in block_files(g["embeddings"], "embeddings")}
    # after the data: a crash leaves no "complete"
    g.attrs.update(sealed({**attrs, "complete": True, CHECKSUMS: sums}))
    move_into_place(work, path)


def move_into_place(work: Path, path: str | Path) -> None:
    """Replace `path` by the finished store at `work`."""
    path = Path(path)
    if path.exists():
        shutil.rmtree(path)
    work.rename(path)
