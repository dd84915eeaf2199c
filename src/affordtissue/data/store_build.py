"""A video store's build lifecycle: prepare, resume, repair, finish (the embed stage writes the
features in between).

A build happens at `<out>.partial` and is renamed to `<out>` once complete; a re-run with the
same attributes resumes at the first unwritten block, and any other attributes start from
scratch. Each block's file checksums are recorded right after it is written, in a record file
of its own beside the store (stores module docstring, "Block records"). A resumed build, and a
complete store found damaged (a file missing, truncated or altered), keep only the blocks whose
files match their checksums: the others are dropped and rebuilt, damaged array metadata is
rewritten from a fresh layout, and the store ends byte-identical to a clean build. A complete
store is verified before "nothing to do".

`plan_build` (one process, rank 0 under torchrun) decides what is still to write; the writers
record each block (`stores.record_block`); `finish_build` (rank 0, once every writer is done)
verifies every block against its record, writes the final attributes and renames the store
into place.
"""

from __future__ import annotations

import errno
import logging
import os
import re
import shutil
from pathlib import Path

from affordtissue.data.compat import differences
from affordtissue.data.stores import (
    ATTRS_DIGEST,
    CHECKSUMS,
    META,
    PROGRESS_ATTRS,
    Damage,
    StoreDamaged,
    StoreWriteFailed,
    attrs_digest,
    block_entries,
    block_files,
    block_record_path,
    create_video_store,
    file_digest,
    file_problem,
    move_into_place,
    partial_path,
    read_attrs,
    read_block_records,
    records_path,
    store_damage,
    with_records,
    write_block_record,
)

log = logging.getLogger(__name__)


def plan_build(out: Path, attrs: dict, n: int, arrays: dict, shard_rows: int, world: int = 1) -> dict:
    """Verify a complete store (nothing to do) or prepare the build (_prepare); which blocks are
    still to write. Run by one process (rank 0); `world` is the number of ranks that will write."""
    stored = read_attrs(out) if out.exists() else None
    if out.exists() and stored is None:
        log.warning("video store %s has no readable group metadata (%s/zarr.json); rebuilding it", out, out)
    if stored is not None and stored.get("complete") and not _differs(stored, attrs, n, shard_rows):
        damage = store_damage(out)
        if not damage:
            log.info("video store %s is complete, up to date and verified; nothing to do", out)
            return {"done": True, "attrs": stored}
        log.warning("video store %s is damaged (%d files differ from their checksums); repairing it:\n  %s",
                    out, len(damage), "\n  ".join(map(str, damage)))
        work = partial_path(out)
        if work.exists():
            shutil.rmtree(work)
        shutil.rmtree(records_path(work), ignore_errors=True)
        out.rename(work)  # repaired where builds happen, then renamed back
    g, resumed = _prepare(out, attrs, n, arrays, shard_rows)
    work = partial_path(out)
    rows = int(g.attrs["shard_rows"])
    nblocks = -(-n // rows)
    records = read_block_records(records_path(work))
    todo = [b for b in range(nblocks) if b not in records]
    done = sum(min(n, (b + 1) * rows) - b * rows for b in records)
    log.info("store %s: %s float16, shards of %d rows (%d blocks)%s", out,
             ", ".join(f"{k} {(n, *sh)}" for k, sh in arrays.items()), rows, nblocks,
             f"; resuming, {done}/{n} rows already written and verified" if resumed else "")
    worlds = sorted({rec["world"] for rec in records.values() if rec.get("world") is not None})
    if resumed and worlds and worlds != [world]:
        log.info("the kept blocks were written by a run of %s rank(s); this run has %d: blocks are laid out "
                 "from their first row, so the store does not depend on the number of ranks",
                 " and ".join(map(str, worlds)), world)
    return {"done": False, "rows": rows, "nblocks": nblocks, "todo": todo, "rows_done": done}


def _prepare(out: Path, attrs: dict, n: int, shapes: dict, shard_rows: int):
    """(group, resumed?) of the store to build in: resume a matching partial build (or an
    incomplete store at `out`), keeping only its blocks whose files match their records
    (_settle_blocks), else start a fresh one at `<out>.partial` with an empty sidecar of block
    records. Run by one process (rank 0) before any block is written."""
    import zarr

    work = partial_path(out)
    records = records_path(work)
    if not work.exists():
        shutil.rmtree(records, ignore_errors=True)  # no store of its own: left by a removed build
        if out.exists():
            stored = read_attrs(out)
            if stored is not None and not stored.get("complete") and not _differs(stored, attrs, n, shard_rows):
                out.rename(work)  # an interrupted build left in place: resume it
    if work.exists():
        stored = read_attrs(work)
        why = "unreadable" if stored is None else "; ".join(_differs(stored, attrs, n, shard_rows))
        why = why or _restore_metadata(work, stored, n, shapes, shard_rows)
        if not why:
            _remove_write_leftovers(work)
            g = zarr.open_group(str(work), mode="r+")
            _settle_blocks(out, g, work, [*shapes, "written"])
            return g, True
        log.info("discarding partial store %s: %s", work, why)
        shutil.rmtree(work)
    shutil.rmtree(records, ignore_errors=True)  # the records of a discarded build
    g = create_video_store(work, n, shapes, attrs, shard_rows)
    records.mkdir(parents=True)
    return g, False


# Zarr's local store writes a file at `<name minus its last suffix>.<32 hex>.partial` and renames
# it into place: a process killed in between leaves that file behind.
_ZARR_TEMP = re.compile(r".+\.[0-9a-f]{32}\.partial")


def _remove_write_leftovers(work: Path) -> None:
    """Delete the temporary files of writes a killed build left unfinished inside `work`, so the
    resumed store holds exactly the files a clean build writes."""
    for f in sorted(work.rglob("*.partial")):
        if f.is_file() and _ZARR_TEMP.fullmatch(f.name):
            log.info("removing %s, left by an interrupted write", f)
            f.unlink()


def _restore_metadata(work: Path, stored: dict, n: int, shapes: dict, shard_rows: int) -> str:
    """Rewrite missing or altered array metadata of `work` from a fresh empty store of the same
    layout; why the store cannot be resumed ("" when it can)."""
    import shutil
    import tempfile

    with tempfile.TemporaryDirectory(prefix="affordtissue-layout-") as tmp:
        fresh = Path(tmp) / "fresh.zarr"
        ref = dict(create_video_store(fresh, n, shapes, {}, shard_rows).attrs)[CHECKSUMS]
        sums = stored.get(CHECKSUMS)
        if list(sums) != list(ref):
            return "its recorded files are not the layout of these arrays"
        for rel, digest in ref.items():
            if not rel.endswith("/" + META):
                continue
            if sums[rel] != digest:  # another Zarr writes other metadata: a resume would differ
                return f"{rel} was recorded as sha256 {sums[rel]}, a fresh layout writes {digest}"
            if file_digest(work / rel) != digest:
                log.warning("store %s: %s is missing or altered; rewriting it from a fresh layout", work, rel)
                shutil.copyfile(fresh / rel, work / rel)
    return ""


def _settle_blocks(out: Path, g, work: Path, names: list[str]) -> None:
    """Bring a store being resumed to the state a build continues from: a block is kept when all
    its files match its record (its sidecar record, or the attribute entries of a store that was
    complete and is being repaired: those become sidecar records); every other block is
    unrecorded and its files deleted, so the build rebuilds it; the attribute entries of blocks
    are null, `complete` false. Crash-safe in this order: new records, the attributes, the
    dropped records, the dropped files."""
    records_dir = records_path(work)
    sums = dict(g.attrs[CHECKSUMS])
    records = read_block_records(records_dir)
    n, rows = int(g["written"].shape[0]), int(g.attrs["shard_rows"])
    adopt, drop_blocks, drop_files = {}, [], []
    for b in range(len(block_files(g["written"], "written")) - 1):
        rels = block_entries(g, names, b)
        start, stop = b * rows, min(n, (b + 1) * rows)
        rec = records.get(b)
        if rec is not None and sorted(rec["files"]) != sorted(rels):
            log.warning("video store %s: the record of rows %d..%d names other files (%s, expected %s); "
                        "rebuilding the block", out, start, stop - 1, sorted(rec["files"]), sorted(rels))
            rec = None
        recorded = rec["files"] if rec is not None else (
            {r: sums[r] for r in rels} if all(sums.get(r) is not None for r in rels) else None)
        bad = [] if recorded is None else [
            Damage(r.split("/", 1)[0], r, p, start, stop) for r in rels
            if (p := file_problem(recorded[r], file_digest(work / r)))]
        if bad:
            log.warning("video store %s: rebuilding the damaged block of rows %d..%d (%s)", out, start, stop - 1,
                        "; ".join(map(str, bad)))
        if recorded is None or bad:
            drop_blocks.append(b)
            drop_files += [r for r in rels if (work / r).exists()]
        elif b not in records:
            adopt[b] = recorded
    for b, files in adopt.items():
        write_block_record(records_dir, b, (b * rows, min(n, (b + 1) * rows)), files, world=None)
    layout = {k: (v if k.endswith("/" + META) else None) for k, v in sums.items()}
    if sums != layout or g.attrs.get("complete"):
        g.attrs.update({"complete": False, CHECKSUMS: layout})
    for b in drop_blocks:
        block_record_path(records_dir, b).unlink(missing_ok=True)
    for r in drop_files:
        (work / r).unlink(missing_ok=True)


def _differs(stored: dict, attrs: dict, n: int, shard_rows: int) -> list[str]:
    want = {**attrs, "n": n, "shard_rows": max(1, min(shard_rows, n))}
    out = differences({k: v for k, v in stored.items() if k not in PROGRESS_ATTRS}, want)
    if not isinstance(stored.get(CHECKSUMS), dict) or ATTRS_DIGEST not in stored:
        out.append(f"{CHECKSUMS}: no file checksums recorded (a store from before verified stores)")
    elif attrs_digest(stored) != stored[ATTRS_DIGEST]:
        out.append(f"{ATTRS_DIGEST}: the attributes have changed since the store was created")
    return out


def write_failed(out: Path, work: Path, start: int, stop: int, err: OSError) -> StoreWriteFailed:
    """The named error of a failed block write: what is kept, and that a re-run resumes."""
    kept = len(read_block_records(records_path(work)))
    reason = f"{err.strerror} ({os.strerror(err.errno)})" if err.strerror and err.errno and \
        err.strerror != os.strerror(err.errno) else (err.strerror or str(err))
    e = StoreWriteFailed(
        f"video store {out}: writing rows {start}..{stop - 1} into {work} failed: {reason}"
        f"{f' [{errno.errorcode.get(err.errno, err.errno)}]' if err.errno else ''}; "
        f"the {kept} block(s) written and recorded before are kept: "
        f"{'free disk space, then ' if err.errno == errno.ENOSPC else ''}re-run embed-video for this store, "
        f"which resumes at the first unrecorded block")
    e.errno = err.errno
    return e


def finish_build(out: Path, work: Path, names: list[str], nblocks: int) -> dict:
    """Rank 0, once every rank is done: verify every block against its record, write the final
    attributes (every checksum, `complete` true) in one write, drop the sidecar, rename into place."""
    import zarr

    g = zarr.open_group(str(work), mode="r+")
    records = read_block_records(records_path(work))
    missing = [b for b in range(nblocks) if b not in records]
    if missing:
        raise RuntimeError(f"video store {work}: blocks {missing[:10]}{' ...' if len(missing) > 10 else ''} "
                           f"({len(missing)} of {nblocks}) were never recorded: re-run embed-video to resume")
    rows, n = int(g.attrs["shard_rows"]), int(g.attrs["n"])
    bad = [Damage(rel.split("/", 1)[0], rel, p, b * rows, min(n, (b + 1) * rows))
           for b, rec in sorted(records.items()) for rel, digest in rec["files"].items()
           if (p := file_problem(digest, file_digest(work / rel)))]
    if bad:
        raise StoreDamaged(f"video store {work}: {len(bad)} block files differ from the records written with "
                           f"them (changed since by the disk or by another writer):\n  "
                           + "\n  ".join(map(str, bad)) + "\nre-run embed-video, which rebuilds those blocks",
                           work, bad)
    sums = with_records(dict(g.attrs[CHECKSUMS]), records)
    written = g["written"][:]
    pending = [k for k, v in sums.items() if v is None]
    if not written.all() or pending:
        raise RuntimeError(f"video store {work}: {int((~written).sum())} rows were never written, "
                           f"{len(pending)} files never recorded ({pending[:3]})")
    g.attrs.update({"complete": True, CHECKSUMS: sums})  # the one write of the final attributes
    shutil.rmtree(records_path(work))
    move_into_place(work, out)
    return read_attrs(out)
