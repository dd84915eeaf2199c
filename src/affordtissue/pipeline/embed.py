"""The embed stages: run a frozen encoder once into a Zarr store (`embed-text`, `embed-video`).

Video features are written by sample index into preallocated arrays, one shard block at a time,
and a block's `written` flags are set only after its features are stored (the dinov2
feature-extraction habit: assert every row was written). A build happens at `<out>.partial`
and is renamed to `<out>` once complete; a re-run with the same attributes resumes at the first
unwritten block and ends byte-identical to a clean run, because batches are laid out from the
block start and the encoder is deterministic; any other attributes start from scratch.

Each block's file checksums are recorded right after it is written, in a record file of its own
beside the store (stores module docstring, "Block records"). A resumed build, and a complete
store found damaged (a file missing, truncated or altered), keep only the blocks whose files
match their checksums: the others are dropped and rebuilt, damaged array metadata is rewritten
from a fresh layout, and the store ends byte-identical to a clean build. A complete store is
verified before "nothing to do".

Under torchrun (WORLD_SIZE > 1: `Ranks`, `process_group`) the ranks build one store together:
rank 0 alone prepares it (`_plan`) and tells every rank the blocks still to embed; rank r takes
every world-th of them, writing only its blocks' files and records; once all are done rank 0
verifies every block, writes the final attributes and renames the store into place
(`_finish`). Blocks and batches do not depend on the number of ranks, so the bytes are those of
a one-process build and a partial store resumes under any number of ranks (docs/pipeline.md,
"Distributed embedding").

One run at a time builds a store: the run's rank 0 holds an exclusive lock on `<out>.lock`
beside the store (io/lock.py) from its start to its end, and a second run on the same store
stops at once naming the holder's pid. The lock file is removed when the run ends; a killed
run's lock is released by the kernel, and its file is taken over by the next run.
"""

from __future__ import annotations

import argparse
import datetime
import errno
import hashlib
import json
import logging
import math
import os
import shutil
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import h5py
import numpy as np

from affordtissue.config import choices, device_of, load_params, section
from affordtissue.constants import PAIRS, STORES_DIR, store_path, text_store_path
from affordtissue.data.compat import differences
from affordtissue.data.stores import (
    ATTRS_DIGEST,
    CHECKSUMS,
    DEFAULT_SHARD_ROWS,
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
    record_block,
    records_path,
    store_damage,
    with_records,
    write_block_record,
    write_text_store,
)
from affordtissue.encoders import code_version
from affordtissue.encoders.video import MIN_FRAMES
from affordtissue.io.cores import env_threads, threads_per_process
from affordtissue.io.lock import OutputLock

log = logging.getLogger(__name__)


def _clip_fields(clip_cfg) -> dict:
    c = clip_cfg if isinstance(clip_cfg, dict) else asdict(clip_cfg)
    return {"clip_frames": int(c["frames"]), "clip_stride": int(c["stride"]), "clip_size": [int(v) for v in c["px"]]}


def embed_text_store(out_path, name: str, siglip2_model: str, siglip2_revision: str, surgery: str,
                     template: str, batch_size: int, device="cpu") -> dict:
    """Encode every prompt variant x pair (prompt_row order) into a text store; returns its attrs.

    Keyword names are TextEncoderConfig's fields: `embed_text_store(out, **asdict(cfg), device=d)`.
    """
    from affordtissue.encoders.text import PROMPT_VARIANTS, all_prompts, load_text_encoder

    prompts, keys = all_prompts(template, surgery)
    enc = load_text_encoder(name, siglip2_model, device, batch_size, revision=siglip2_revision)
    t0 = time.perf_counter()
    emb = enc.encode(prompts)
    if emb.shape != (len(prompts), enc.info["dim"]) or not np.isfinite(emb).all():
        raise RuntimeError(f"text encoder {name} gave {emb.shape} (finite: {np.isfinite(emb).all()}), "
                           f"expected ({len(prompts)}, {enc.info['dim']}) finite")
    digest = hashlib.sha256(("\n".join(prompts) + "|" + enc.info["weights_sha256"]).encode()).hexdigest()[:16]
    attrs = {
        **enc.info, "dtype": "float32", "prompts": prompts, "keys": keys,
        "variants": {k: list(v) for k, v in PROMPT_VARIANTS.items()}, "pairs": [f"{a}-{t}" for a, t in PAIRS],
        "template": template, "surgery": surgery, "code_version": code_version(), "fingerprint": digest,
    }
    write_text_store(out_path, emb, attrs)
    log.info("text store %s: %s, %d prompts x %d dims (%s parameters) in %.1fs", out_path, name,
             emb.shape[0], emb.shape[1], f"{enc.info['params']:,}", time.perf_counter() - t0)
    return attrs


def _samples_info(samples_path) -> tuple[tuple, dict]:
    path = Path(samples_path)
    if not path.exists():
        raise FileNotFoundError(f"decoded store not found: {path} (run the decode stage)")
    from affordtissue.data.samples import clip_shape

    with h5py.File(path, "r") as f:
        return clip_shape(f, path), dict(f.attrs)


def video_store_attrs(encoder, clips_shape, samples_attrs: dict, context: str, clip_cfg, batch_size: int,
                      shapes) -> dict:
    """Everything a video store records about how it was made (no progress fields)."""
    info = encoder.info
    # A weights file's name is its revision (torchvision's carry a hash prefix); else the library's.
    revision = Path(info["weights_file"]).name if "weights_file" in info else f"torchvision {info['torchvision']}"
    return {
        "encoder": info["encoder"], "weights": info["weights"], "weights_sha256": info["weights_sha256"],
        "state_sha256": info["state_sha256"], "revision": revision,
        "torchvision": info["torchvision"], "seed": info["seed"], "params": info["params"],
        "preprocessing": info["preprocessing"], "mean": info["mean"], "std": info["std"],
        "amp": info["amp"], "amp_requested": info.get("amp_requested", info["amp"]), "dtype": "float16",
        "stages": info["stages"],
        "feature_shapes": {f"stage{s}": list(sh) for s, sh in zip(info["stages"], shapes)},
        "context": context, "input_frames": int(clips_shape[1]) if context == "clip" else MIN_FRAMES,
        **_clip_fields(clip_cfg), "batch_size": int(batch_size),
        "fingerprint": samples_attrs.get("fingerprint"), "samples_code_version": samples_attrs.get("code_version"),
        "code_version": code_version(),
    }


def _check_clips(clips_shape, samples_attrs, clip_fields, samples_path) -> None:
    t, h, w = clips_shape[1:4]
    want = (clip_fields["clip_frames"], *clip_fields["clip_size"])
    if (t, h, w) != tuple(want):
        raise ValueError(f"{samples_path}: clips are {t} frames of {h}x{w}, but clip params say "
                         f"{want[0]} frames of {want[1]}x{want[2]}: re-run decode")
    decoded = samples_attrs.get("params") or "{}"
    decoded = decoded if isinstance(decoded, dict) else json.loads(decoded)
    stride = decoded.get("clip", {}).get("stride")
    if stride is not None and int(stride) != clip_fields["clip_stride"]:
        raise ValueError(f"{samples_path}: decoded at clip.stride {stride}, params say "
                         f"{clip_fields['clip_stride']}: re-run decode")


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
            g = zarr.open_group(str(work), mode="r+")
            _settle_blocks(out, g, work, [*shapes, "written"])
            return g, True
        log.info("discarding partial store %s: %s", work, why)
        shutil.rmtree(work)
    shutil.rmtree(records, ignore_errors=True)  # the records of a discarded build
    g = create_video_store(work, n, shapes, attrs, shard_rows)
    records.mkdir(parents=True)
    return g, False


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


# ---- ranks: one process, or one of several under torchrun ----

GROUP_TIMEOUT_S = 1800


class RankFailed(RuntimeError):
    """Another rank of a distributed embed run failed: nothing was marked complete."""


@dataclass(frozen=True)
class Ranks:
    """This process's place in a torchrun job (`WORLD_SIZE` etc.); world 1 is a plain run."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1

    @classmethod
    def from_env(cls, env=None) -> "Ranks":
        env = os.environ if env is None else env
        try:
            world = int(env.get("WORLD_SIZE", "1"))
            if world <= 1:
                return cls()
            missing = [k for k in ("RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT") if k not in env]
            if missing:
                raise ValueError(f"WORLD_SIZE={world} is set but {missing} are not: start embed-video under "
                                 f"torchrun (docs/pipeline.md, Distributed embedding)")
            ranks = cls(int(env["RANK"]), world, int(env["LOCAL_RANK"]), int(env.get("LOCAL_WORLD_SIZE", world)))
        except (TypeError, ValueError) as err:
            raise ValueError(f"torchrun environment: {err}") from None
        if not (0 <= ranks.rank < world and 0 <= ranks.local_rank < ranks.local_world):
            raise ValueError(f"torchrun environment: rank {ranks.rank} of {world}, local rank {ranks.local_rank} "
                             f"of {ranks.local_world}")
        return ranks

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def leader(self) -> bool:
        return self.rank == 0

    def gather(self, obj) -> list:
        """`obj` of every rank, in rank order (a collective: every rank waits for all)."""
        if not self.distributed:
            return [obj]
        import torch.distributed as dist

        out = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def from_leader(self, fn, what: str):
        """fn() run by rank 0 alone, its result (or the news of its failure) sent to every rank."""
        if not self.distributed:
            return fn()
        import torch.distributed as dist

        box = [None]
        if self.leader:
            try:
                box = [("ok", fn())]
            except Exception as err:
                dist.broadcast_object_list([("error", f"{type(err).__name__}: {err}")], src=0)
                raise
        dist.broadcast_object_list(box, src=0)
        status, value = box[0]
        if status == "error":
            raise RankFailed(f"rank 0 failed while {what}: {value}")
        return value


@contextmanager
def process_group(ranks: Ranks, device):
    """The torch.distributed process group of a torchrun job (nccl on CUDA, gloo on the CPU);
    nothing for one process, or when the caller already made one."""
    import torch
    import torch.distributed as dist

    if not ranks.distributed or dist.is_initialized():
        yield
        return
    timeout = datetime.timedelta(seconds=GROUP_TIMEOUT_S)
    if device.type == "cuda":
        torch.cuda.set_device(device)
        dist.init_process_group("nccl", timeout=timeout, device_id=device)
    else:
        dist.init_process_group("gloo", timeout=timeout)
    yield  # left to the process's exit after a failure: a collective with a dead peer can hang
    dist.destroy_process_group()


def rank_device(device, ranks: Ranks):
    """The torch device of this rank: `cuda` (or `auto` resolved to it) is cuda:LOCAL_RANK when
    several ranks run; one named GPU (cuda:N) for several ranks on a node is an error."""
    import torch

    device = torch.device(device)
    if device.type != "cuda" or not ranks.distributed:
        return device
    if device.index is not None:
        if ranks.local_world > 1:
            raise ValueError(f"device {device} names one GPU, but torchrun started {ranks.local_world} ranks "
                             f"on this node: set device to auto or cuda (rank r uses cuda:LOCAL_RANK)")
        return device
    if ranks.local_rank >= torch.cuda.device_count():
        raise ValueError(f"local rank {ranks.local_rank} has no GPU: this node has {torch.cuda.device_count()}; "
                         f"start at most that many ranks per node (--nproc-per-node)")
    return torch.device("cuda", ranks.local_rank)


def rank_threads(ranks: Ranks, env=None) -> int | None:
    """CPU threads for this process: $AFFORDTISSUE_THREADS when set, else the cores this
    process may use divided by the ranks on its node (at least 1) when several run, else
    None (torch's default). The thread count does not change the stored bits (docs/pipeline.md)."""
    if not ranks.distributed:
        return env_threads(env)
    return threads_per_process(ranks.local_world, env=env)


# ---- the video store build ----

def embed_video_store(samples_path, out_path, *, name: str, weights: str, stages, seed: int, context: str,
                      batch_size: int, amp: str, clip_cfg, device="cpu", shard_rows: int = DEFAULT_SHARD_ROWS) -> dict:
    """Run a frozen video encoder over every decoded sample into a sharded Zarr store; its attrs.

    Under torchrun (WORLD_SIZE > 1) every rank calls this: the ranks share the blocks out and
    write them into the same store (module docstring); each returns the finished store's attrs."""
    import torch

    ranks = Ranks.from_env()
    device = rank_device(device, ranks)
    threads = rank_threads(ranks)
    if threads is not None:
        torch.set_num_threads(threads)
    lock = OutputLock(out_path, "video store")
    with process_group(ranks, device):
        # Rank 0 alone holds the store's lock, from before the encoder loads to after the store
        # is renamed into place; a second run on the store stops here, naming the holder.
        ranks.from_leader(lambda: lock.acquire(), f"locking {out_path}")
        try:
            return _embed_video(ranks, samples_path, Path(out_path), name=name, weights=weights, stages=stages,
                                seed=seed, context=context, batch_size=batch_size, amp=amp, clip_cfg=clip_cfg,
                                device=device, shard_rows=shard_rows)
        finally:
            lock.release()


def _plan(out: Path, attrs: dict, n: int, arrays: dict, shard_rows: int, ranks: Ranks) -> dict:
    """Rank 0: verify a complete store (nothing to do) or prepare the build (_prepare); which
    blocks are still to embed."""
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
    if resumed and worlds and worlds != [ranks.world]:
        log.info("the kept blocks were written by a run of %s rank(s); this run has %d: blocks are laid out "
                 "from their first row, so the store does not depend on the number of ranks",
                 " and ".join(map(str, worlds)), ranks.world)
    return {"done": False, "rows": rows, "nblocks": nblocks, "todo": todo, "rows_done": done}


def _embed_video(ranks: Ranks, samples_path, out: Path, *, name, weights, stages, seed, context, batch_size, amp,
                 clip_cfg, device, shard_rows) -> dict:
    import torch
    import zarr
    from tqdm import tqdm

    from affordtissue.data.samples import read_clips
    from affordtissue.encoders.video import load_video_encoder
    from affordtissue.io.heap import release_freed

    clips_shape, samples_attrs = _samples_info(samples_path)
    _check_clips(clips_shape, samples_attrs, _clip_fields(clip_cfg), samples_path)
    n = int(clips_shape[0])
    if device.type == "cuda":  # the same algorithms on a re-run, so a resumed store is identical
        torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic = False, True
    encoder = load_video_encoder(name, weights, stages, seed, device, amp)
    shapes = encoder.feature_shapes(clips_shape[1], clips_shape[2:4], context)
    attrs = video_store_attrs(encoder, clips_shape, samples_attrs, context, clip_cfg, batch_size, shapes)
    arrays = {f"stage{s}": sh for s, sh in zip(encoder.stages, shapes)}
    names = [*arrays, "written"]

    if ranks.leader:
        log.info("samples: %d from %s (fingerprint %s); clips %s uint8, context %s", n, samples_path,
                 attrs["fingerprint"], clips_shape[1:], context)
    t0 = time.perf_counter()
    plan = ranks.from_leader(lambda: _plan(out, attrs, n, arrays, shard_rows, ranks), f"preparing {out}")
    if plan["done"]:
        return plan["attrs"]
    work, rows = partial_path(out), plan["rows"]
    mine = plan["todo"][ranks.rank::ranks.world]  # whole blocks, shared out in turn
    span = {b: (b * rows, min(n, (b + 1) * rows)) for b in plan["todo"]}
    if ranks.distributed and ranks.leader:
        log.info("%d ranks embed %d blocks; rank 0 shows its own %d (%d threads each on the CPU)", ranks.world,
                 len(plan["todo"]), len(mine), torch.get_num_threads())
    g = zarr.open_group(str(work), mode="r+")
    failure = None
    try:
        desc = f"embed {name}/{context}" + (f" rank 0/{ranks.world}" if ranks.distributed else "")
        with tqdm(total=sum(b - a for a, b in (span[k] for k in mine)), unit="clip", desc=desc, mininterval=2.0,
                  smoothing=0.1, disable=not ranks.leader) as bar:
            for b in mine:
                start, stop = span[b]
                release_freed()  # the previous block's buffers, back to the OS (heap.py)
                clips = read_clips(samples_path, start, stop)                     # (b, T, H, W, 3) uint8
                block = {k: np.empty((stop - start, *sh), np.float16) for k, sh in arrays.items()}
                for i in range(0, stop - start, batch_size):
                    feats = encoder.embed(clips[i:i + batch_size], context)       # [(B, C, h, w)]
                    for k, f in zip(arrays, feats):
                        block[k][i:i + len(f)] = f.cpu().numpy()
                    bar.update(len(feats[0]))
                for k, arr in block.items():
                    if not np.isfinite(arr).all():
                        raise FloatingPointError(
                            f"{name} {k}: non-finite features in rows {start}..{stop - 1} after the float16 "
                            f"cast (float16 max is 65504): the encoder's activations overflow")
                try:
                    for k, arr in block.items():
                        g[k][start:stop] = arr
                    g["written"][start:stop] = True
                    record_block(g, work, b, names, ranks.world, ranks.rank)
                except OSError as err:
                    raise _write_failed(out, work, start, stop, err) from err
    except Exception as err:
        failure = err
    failed = [(r, why) for r, why in enumerate(ranks.gather(
        None if failure is None else f"{type(failure).__name__}: {failure}")) if why]
    if failure is not None:
        raise failure
    if failed:
        raise RankFailed(f"video store {out}: " + "; ".join(f"rank {r} failed: {why}" for r, why in failed)
                         + f"\nnothing was marked complete; the blocks written and recorded are kept in {work}: "
                           f"re-run embed-video to resume")
    final = ranks.from_leader(lambda: _finish(out, work, names, plan["nblocks"]), f"finishing {out}")
    if ranks.leader:
        dt, done = time.perf_counter() - t0, n - plan["rows_done"]
        log.info("video store %s complete: %d clips embedded in %.1fs (%.2f clips/s%s)", out, done, dt,
                 done / dt if dt > 0 else math.inf, f", {ranks.world} ranks" if ranks.distributed else "")
    return final


def _write_failed(out: Path, work: Path, start: int, stop: int, err: OSError) -> StoreWriteFailed:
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


def _finish(out: Path, work: Path, names: list[str], nblocks: int) -> dict:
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


# ---- CLI (affordtissue embed-text / embed-video) ----

def add_embed_text_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--out-dir", help="build every text store the params need here (<name>.zarr each; "
                                     "config.text_encoders_needed), removing any other")
    p.add_argument("--encoder", choices=choices("text_encoder", "name"), help="build one store (with --out)")
    p.add_argument("--out", help="store path of --encoder's store")


def text_store_current(path: Path, cfg) -> bool:
    """Whether `path` holds a verified, complete text store of `cfg` (its name, prompt template,
    surgery and, for siglip2, model and requested revision): nothing to rebuild."""
    from affordtissue.data.stores import open_text_store

    attrs = read_attrs(path)
    if attrs is None:
        return False
    want = {"encoder": cfg.name, "template": cfg.template, "surgery": cfg.surgery}
    if cfg.name == "siglip2":
        want.update(weights=cfg.siglip2_model, revision_requested=cfg.siglip2_revision)
    if differences(attrs, want):
        return False
    try:
        open_text_store(path)
    except ValueError as e:  # damaged or incomplete: rebuilt
        log.info("text store %s will be rebuilt: %s", path, str(e).splitlines()[0])
        return False
    return True


def embed_text_stores(params: dict, out_dir) -> list[Path]:
    """Every text store the params need (config.text_encoders_needed) in `out_dir`, building
    only those missing, stale or damaged, and removing stores no longer needed."""
    from affordtissue.config import text_encoders_needed

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = section(params, "text_encoder")
    names = text_encoders_needed(params)
    paths = []
    for name in names:
        path, c = text_store_path(out_dir, name), replace(cfg, name=name)
        if text_store_current(path, c):
            log.info("text store %s is complete, current and verified; kept", path)
        else:
            embed_text_store(path, **asdict(c), device=device_of(params))
        paths.append(path)
    for extra in sorted(set(out_dir.iterdir()) - set(paths)):
        log.info("removing %s: no params name its text encoder (needed: %s)", extra, names)
        shutil.rmtree(extra) if extra.is_dir() else extra.unlink()
    return paths


def run_embed_text(args) -> int:
    params = load_params(args.params)
    if args.out_dir:
        if args.encoder or args.out:
            raise ValueError("--out-dir builds every needed store; --encoder/--out build one")
        embed_text_stores(params, args.out_dir)
        return 0
    if not (args.encoder and args.out):
        raise ValueError("give --out-dir, or --encoder and --out")
    cfg = replace(section(params, "text_encoder"), name=args.encoder)
    embed_text_store(args.out, **asdict(cfg), device=device_of(params))
    return 0


def add_embed_video_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--samples", default="data/decoded/samples.h5", help="decoded HDF5 store")
    p.add_argument("--encoder", choices=choices("vision_encoder", "name"), help="default: vision_encoder.name")
    p.add_argument("--context", choices=choices("vision_encoder", "context"), help="default: vision_encoder.context")
    p.add_argument("--out", help=f"store path (default {STORES_DIR}/video_<encoder>_<context>.zarr)")


def run_embed_video(args) -> int:
    """One process, or one rank of a torchrun job (`${embed.launcher} stages/embed_video.py`):
    rank 0 alone logs progress; the others log warnings and errors only."""
    if not Ranks.from_env().leader:
        logging.getLogger("affordtissue").setLevel(logging.WARNING)
    params = load_params(args.params)
    cfg, clip = section(params, "vision_encoder"), section(params, "clip")
    name, context = args.encoder or cfg.name, args.context or cfg.context
    embed_video_store(
        args.samples, args.out or store_path(STORES_DIR, "video", name, context), name=name,
        weights=cfg.weights_for(name), stages=cfg.stages_for(name), seed=cfg.seed, context=context,
        batch_size=cfg.batch_size, amp=cfg.amp, clip_cfg=clip, device=device_of(params),
    )
    return 0
