"""The embed stages: run a frozen encoder once into a Zarr store (`embed-text`, `embed-video`).

Video features are written by sample index into preallocated arrays, one shard block at a time,
and a block's `written` flags are set only after its features are stored (the dinov2
feature-extraction habit: assert every row was written). Batches are laid out from the block
start and the encoder is deterministic, so a resumed or repaired build ends byte-identical to a
clean run. The store's lifecycle around the writing (prepare, resume, repair, finish) is
`data/store_build.py`'s.

Under torchrun (WORLD_SIZE > 1: `io.distributed.Ranks`) the ranks build one store together:
rank 0 alone prepares it (`store_build.plan_build`) and tells every rank the blocks still to
embed; rank r takes every world-th of them, writing only its blocks' files and records; once all
are done rank 0 verifies every block, writes the final attributes and renames the store into
place (`store_build.finish_build`). Blocks and batches do not depend on the number of ranks, so
the bytes are those of a one-process build and a partial store resumes under any number of
ranks (docs/pipeline.md, "Distributed embedding").

One run at a time builds a store: the run's rank 0 holds an exclusive lock on `<out>.lock`
beside the store (io/lock.py) from its start to its end, and a second run on the same store
stops at once naming the holder's pid. The lock file is removed when the run ends; a killed
run's lock is released by the kernel, and its file is taken over by the next run.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import os
import shutil
import time
from dataclasses import asdict, replace
from pathlib import Path

import h5py
import numpy as np

from affordtissue.config import check_text_name, check_vision_name, choices, device_of, load_params
from affordtissue.constants import PAIRS, STORES_DIR, store_path, text_store_path
from affordtissue.data.compat import differences
from affordtissue.data.store_build import finish_build, plan_build, write_failed
from affordtissue.data.stores import (
    DEFAULT_SHARD_ROWS,
    partial_path,
    read_attrs,
    record_block,
    write_text_store,
)
from affordtissue.encoders import code_version
from affordtissue.encoders.common import MIN_FRAMES
from affordtissue.encoders.weights import IMAGENET
from affordtissue.io.distributed import (
    RankFailed,
    Ranks,
    process_group,
    rank_device,
    rank_threads,
)
from affordtissue.io.lock import OutputLock

log = logging.getLogger(__name__)


def _clip_fields(clip_cfg) -> dict:
    c = clip_cfg if isinstance(clip_cfg, dict) else asdict(clip_cfg)
    return {"clip_frames": int(c["frames"]), "clip_stride": int(c["stride"]), "clip_size": [int(v) for v in c["px"]]}


def embed_text_store(out_path, name: str, siglip2_model: str, siglip2_revision: str, surgery: str,
                     template: str, batch_size: int, device="cpu", weights: dict | None = None) -> dict:
    """Encode every prompt variant x pair (prompt_row order) into a text store; returns its attrs.

    Keyword names are TextEncoderConfig's fields: `embed_text_store(out, **asdict(cfg), device=d)`.
    """
    from affordtissue.data.prompts import PROMPT_VARIANTS, all_prompts
    from affordtissue.encoders.text import load_text_encoder

    prompts, keys = all_prompts(template, surgery)
    enc = load_text_encoder(name, siglip2_model, device, batch_size, revision=siglip2_revision,
                            weights=(weights or {}).get(name))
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
    # A weights file's name is its revision (torchvision's carry a hash prefix); else the library's;
    # a timm- or hf- model's is its hub id at the commit its files came from.
    if "hub_id" in info:
        revision = info["revision"]
    else:
        revision = Path(info["weights_file"]).name if "weights_file" in info else f"torchvision {info['torchvision']}"
    hub = {k: info[k] for k in ("hub_id", "hub_revision", "revision_requested", "weight_files", "timm",
                                "transformers", "native_strides", "input") if k in info}
    return {**hub,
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
    plan = ranks.from_leader(lambda: plan_build(out, attrs, n, arrays, shard_rows, ranks.world), f"preparing {out}")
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
                    raise write_failed(out, work, start, stop, err) from err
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
    final = ranks.from_leader(lambda: finish_build(out, work, names, plan["nblocks"]), f"finishing {out}")
    if ranks.leader:
        dt, done = time.perf_counter() - t0, n - plan["rows_done"]
        log.info("video store %s complete: %d clips embedded in %.1fs (%.2f clips/s%s)", out, done, dt,
                 done / dt if dt > 0 else math.inf, f", {ranks.world} ranks" if ranks.distributed else "")
    return final


# ---- CLI (affordtissue embed-text / embed-video) ----

def add_embed_text_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--out-dir", help="build every text store the params need here (<name>.zarr each; "
                                     "config.text_encoders_needed), removing any other")
    p.add_argument("--encoder", help="build one store (with --out): siglip2, minilm, none or hf-<org>--<repo>")
    p.add_argument("--out", help="store path of --encoder's store")
    add_weights_dir_argument(p)


def require_tracked(value: str, param: str, weights_dir) -> None:
    """A weights value that names a file or folder on disk must lie under `weights_dir`, the folder
    dvc.yaml lists as a dependency of the embed stages: DVC hashes what is there, so an overwritten
    weights file reruns them. Names (none, imagenet, hub forms) and missing paths pass here; the
    loaders judge those. No `weights_dir` (the CLI without --weights-dir): no rule."""
    path = Path(value)
    if weights_dir is None or value in ("none", IMAGENET) or not path.exists():
        return
    root = os.path.abspath(weights_dir)
    if os.path.commonpath([os.path.abspath(path), root]) != root:
        raise ValueError(
            f"{param} = {value!r} lies outside {weights_dir}, the folder the DVC embed stages depend "
            f"on, so DVC would not see the file change: move it under {weights_dir}/ and name it there "
            f"(e.g. {Path(weights_dir) / path.name})")


def add_weights_dir_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights-dir", help="refuse a weights file or folder outside this folder (the DVC "
                                         "stages pass the one dvc.yaml lists as their dependency)")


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
    if cfg.name.startswith("hf-"):
        want.update(weights=cfg.weights_for(cfg.name))
    if differences(attrs, want):
        return False
    try:
        open_text_store(path)
    except ValueError as e:  # damaged or incomplete: rebuilt
        log.info("text store %s will be rebuilt: %s", path, str(e).splitlines()[0])
        return False
    return True


def require_text_tracked(cfg, name: str, weights_dir) -> None:
    """Text encoder `name`'s local weights (a siglip2 model folder, an hf- save_pretrained folder)
    under `weights_dir` (require_tracked)."""
    if name == "siglip2":
        require_tracked(cfg.siglip2_model, "text_encoder.siglip2_model", weights_dir)
    elif name.startswith("hf-"):
        require_tracked(cfg.weights_for(name), f"text_encoder.weights.{name}", weights_dir)


def embed_text_stores(params: dict, out_dir, weights_dir=None) -> list[Path]:
    """Every text store the params need (config.text_encoders_needed) in `out_dir`, building
    only those missing, stale or damaged, and removing stores no longer needed; a weights folder
    outside `weights_dir` (when given) is refused first."""
    from affordtissue.config import text_encoders_needed

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = params.text_encoder
    names = text_encoders_needed(params)
    for name in names:  # hf- weights not here: one line before any encoding
        require_text_tracked(cfg, name, weights_dir)
        if name.startswith("hf-"):
            from affordtissue.encoders.hf import resolve

            resolve(name, cfg.weights_for(name), f"text_encoder.weights.{name}")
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
        embed_text_stores(params, args.out_dir, args.weights_dir)
        return 0
    if not (args.encoder and args.out):
        raise ValueError("give --out-dir, or --encoder and --out")
    cfg = replace(params.text_encoder, name=check_text_name(args.encoder, "--encoder"))
    require_text_tracked(cfg, cfg.name, args.weights_dir)
    embed_text_store(args.out, **asdict(cfg), device=device_of(params))
    return 0


def add_embed_video_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--samples", default="data/decoded/samples.h5", help="decoded HDF5 store")
    p.add_argument("--encoder", help="default: vision_encoder.name (a VISION_TABLE name, timm-<arch>, hf-<org>--<repo>)")
    p.add_argument("--context", choices=choices("vision_encoder", "context"), help="default: vision_encoder.context")
    p.add_argument("--out", help=f"store path (default {STORES_DIR}/video_<encoder>_<context>.zarr)")
    add_weights_dir_argument(p)


def run_embed_video(args) -> int:
    """One process, or one rank of a torchrun job (`${embed.launcher} stages/embed_video.py`):
    rank 0 alone logs progress; the others log warnings and errors only."""
    if not Ranks.from_env().leader:
        logging.getLogger("affordtissue").setLevel(logging.WARNING)
    params = load_params(args.params)
    cfg, clip = params.vision_encoder, params.clip
    name, context = check_vision_name(args.encoder or cfg.name, "--encoder"), args.context or cfg.context
    from affordtissue.encoders.video import check_weights

    require_tracked(cfg.weights_for(name), f"vision_encoder.weights.{name}", args.weights_dir)
    check_weights(name, cfg.weights_for(name))  # hub weights not here: one line before any work
    embed_video_store(
        args.samples, args.out or store_path(STORES_DIR, "video", name, context), name=name,
        weights=cfg.weights_for(name), stages=cfg.stages_for(name), seed=cfg.seed, context=context,
        batch_size=cfg.batch_size, amp=cfg.amp, clip_cfg=clip, device=device_of(params),
    )
    return 0
