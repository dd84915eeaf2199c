"""The embed stages: run a frozen encoder once into a Zarr store (`embed-text`, `embed-video`).

Video features are written by sample index into preallocated arrays, one shard block at a time,
and a block's `written` flags are set only after its features are stored (the dinov2
feature-extraction habit: assert every row was written). A build happens at `<out>.partial`
and is renamed to `<out>` once complete; a re-run with the same attributes resumes at the first
unwritten block and ends byte-identical to a clean run, because batches are laid out from the
block start and the encoder is deterministic; any other attributes start from scratch.

Each block's file checksums are recorded right after it is written (stores module docstring). A
resumed build, and a complete store found damaged (a file missing, truncated or altered), keep
only the blocks whose files match their checksums: the others are dropped and rebuilt, damaged
array metadata is rewritten from a fresh layout, and the store ends byte-identical to a clean
build. A complete store is verified before "nothing to do".
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import shutil
import time
from dataclasses import asdict, replace
from pathlib import Path

import h5py
import numpy as np

from .config import choices, device_of, load_params, section
from .constants import PAIRS
from .encoders import code_version
from .encoders.video import MIN_FRAMES
from .stores import (
    ATTRS_DIGEST, CHECKSUMS, DEFAULT_SHARD_ROWS, META, PROGRESS_ATTRS, attrs_digest, block_files,
    create_video_store, file_digest, mismatches, move_into_place, partial_path, read_attrs, record_blocks,
    store_damage, unrecorded_blocks, write_text_store,
)

log = logging.getLogger(__name__)


def _clip_fields(clip_cfg) -> dict:
    c = clip_cfg if isinstance(clip_cfg, dict) else asdict(clip_cfg)
    return {"clip_frames": int(c["frames"]), "clip_stride": int(c["stride"]), "clip_size": [int(v) for v in c["size"]]}


def embed_text_store(out_path, name: str, siglip2_model: str, siglip2_revision: str, surgery: str,
                     template: str, batch_size: int, device="cpu") -> dict:
    """Encode every prompt variant x pair (prompt_row order) into a text store; returns its attrs.

    Keyword names are TextEncoderConfig's fields: `embed_text_store(out, **asdict(cfg), device=d)`.
    """
    from .encoders.text import PROMPT_VARIANTS, all_prompts, load_text_encoder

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
    from .samples import clip_shape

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
    """(group, written mask, resumed?) of the store to build in: resume a matching partial build
    (or an incomplete store at `out`), keeping only its blocks whose files match their recorded
    checksums, else start a fresh one at `<out>.partial`."""
    import shutil

    import zarr

    work = partial_path(out)
    if not work.exists() and out.exists():
        stored = read_attrs(out)
        if stored is not None and not stored.get("complete") and not _differs(stored, attrs, n, shard_rows):
            out.rename(work)  # an interrupted build left in place: resume it
    if work.exists():
        stored = read_attrs(work)
        why = "unreadable" if stored is None else "; ".join(_differs(stored, attrs, n, shard_rows))
        why = why or _restore_metadata(work, stored, n, shapes, shard_rows)
        if not why:
            g = zarr.open_group(str(work), mode="r+")
            _drop_unverified_blocks(out, g, work, [*shapes, "written"])
            return g, g["written"][:], True
        log.info("discarding partial store %s: %s", work, why)
        shutil.rmtree(work)
    g = create_video_store(work, n, shapes, attrs, shard_rows)
    return g, np.zeros(n, bool), False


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


def _drop_unverified_blocks(out: Path, g, work: Path, names: list[str]) -> None:
    """Mark unwritten (delete the files of, null the checksums of) every block of a store being
    resumed whose files do not all match their recorded checksums, so the build rebuilds it."""
    damage = store_damage(work, names)
    sums = dict(g.attrs[CHECKSUMS])
    files = {name: block_files(g[name], name)[1:] for name in names}
    rows = int(g.attrs["shard_rows"])
    drop = []
    for b in range(len(files["written"])):
        rels = [files[name][b] for name in names]
        bad = [str(d) for d in damage if d.file in rels]
        if bad:
            log.warning("video store %s: rebuilding the damaged block of rows %d..%d (%s)", out, b * rows,
                        min(g["written"].shape[0], (b + 1) * rows) - 1, "; ".join(bad))
        if bad or any(sums[r] is None for r in rels):
            drop += rels
    drop = [r for r in drop if sums[r] is not None or (work / r).exists()]
    if not drop:
        return
    # checksums first: a crash between the two leaves recorded files missing, found again next run
    g.attrs.update({"complete": False, CHECKSUMS: {k: None if k in drop else v for k, v in sums.items()}})
    for r in drop:
        (work / r).unlink(missing_ok=True)


def _differs(stored: dict, attrs: dict, n: int, shard_rows: int) -> list[str]:
    want = {**attrs, "n": n, "shard_rows": max(1, min(shard_rows, n))}
    out = mismatches({k: v for k, v in stored.items() if k not in PROGRESS_ATTRS}, want)
    if not isinstance(stored.get(CHECKSUMS), dict) or ATTRS_DIGEST not in stored:
        out.append(f"{CHECKSUMS}: no file checksums recorded (a store from before verified stores)")
    elif attrs_digest(stored) != stored[ATTRS_DIGEST]:
        out.append(f"{ATTRS_DIGEST}: the attributes have changed since the store was created")
    return out


def embed_video_store(samples_path, out_path, *, name: str, weights: str, stages, seed: int, context: str,
                      batch_size: int, amp: str, clip_cfg, device="cpu", shard_rows: int = DEFAULT_SHARD_ROWS) -> dict:
    """Run a frozen video encoder over every decoded sample into a sharded Zarr store; its attrs."""
    import torch
    from tqdm import tqdm

    from .encoders.video import load_video_encoder
    from .samples import read_clips

    out = Path(out_path)
    clips_shape, samples_attrs = _samples_info(samples_path)
    _check_clips(clips_shape, samples_attrs, _clip_fields(clip_cfg), samples_path)
    n = int(clips_shape[0])
    device = torch.device(device)
    if device.type == "cuda":  # the same algorithms on a re-run, so a resumed store is identical
        torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic = False, True
    encoder = load_video_encoder(name, weights, stages, seed, device, amp)
    shapes = encoder.feature_shapes(clips_shape[1], clips_shape[2:4], context)
    attrs = video_store_attrs(encoder, clips_shape, samples_attrs, context, clip_cfg, batch_size, shapes)

    stored = read_attrs(out) if out.exists() else None
    if out.exists() and stored is None:
        log.warning("video store %s has no readable group metadata (%s/zarr.json); rebuilding it", out, out)
    if stored is not None and stored.get("complete") and not _differs(stored, attrs, n, shard_rows):
        damage = store_damage(out)
        if not damage:
            log.info("video store %s is complete, up to date and verified; nothing to do", out)
            return stored
        log.warning("video store %s is damaged (%d files differ from their checksums); repairing it:\n  %s",
                    out, len(damage), "\n  ".join(map(str, damage)))
        work = partial_path(out)
        if work.exists():
            import shutil
            shutil.rmtree(work)
        out.rename(work)  # repaired where builds happen, then renamed back
    arrays = {f"stage{s}": sh for s, sh in zip(encoder.stages, shapes)}
    g, written, resumed = _prepare(out, attrs, n, arrays, shard_rows)
    rows = int(g.attrs["shard_rows"])
    log.info("samples: %d from %s (fingerprint %s); clips %s uint8, context %s", n, samples_path,
             attrs["fingerprint"], clips_shape[1:], context)
    log.info("store %s: %s float16, shards of %d rows%s", out,
             ", ".join(f"{k} {(n, *sh)}" for k, sh in arrays.items()), rows,
             f"; resuming, {int(written.sum())}/{n} rows already written" if resumed else "")

    t0, done0 = time.perf_counter(), int(written.sum())
    with tqdm(total=n, initial=done0, unit="clip", desc=f"embed {name}/{context}", mininterval=2.0,
              smoothing=0.1) as bar:
        for start in range(0, n, rows):
            stop = min(start + rows, n)
            if written[start:stop].all():
                continue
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
                g[k][start:stop] = arr
            g["written"][start:stop] = True
            record_blocks(g, partial_path(out), start // rows, [*arrays, "written"])
            written[start:stop] = True

    if not written.all() or not g["written"][:].all() or unrecorded_blocks(dict(g.attrs), [*arrays, "written"]):
        raise RuntimeError(f"{out}: {int((~written).sum())} rows were never written or recorded")
    g.attrs["complete"] = True
    move_into_place(partial_path(out), out)
    dt = time.perf_counter() - t0
    log.info("video store %s complete: %d clips embedded in %.1fs (%.2f clips/s)", out, n - done0, dt,
             (n - done0) / dt if dt > 0 else math.inf)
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
    from .stores import open_text_store

    attrs = read_attrs(path)
    if attrs is None:
        return False
    want = {"encoder": cfg.name, "template": cfg.template, "surgery": cfg.surgery}
    if cfg.name == "siglip2":
        want.update(weights=cfg.siglip2_model, revision_requested=cfg.siglip2_revision)
    if mismatches(attrs, want):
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
    from .config import text_encoders_needed

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = section(params, "text_encoder")
    names = text_encoders_needed(params)
    paths = []
    for name in names:
        path, c = out_dir / f"{name}.zarr", replace(cfg, name=name)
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
    p.add_argument("--out", help="store path (default data/embeddings/video_<encoder>_<context>.zarr)")


def run_embed_video(args) -> int:
    params = load_params(args.params)
    cfg, clip = section(params, "vision_encoder"), section(params, "clip")
    name, context = args.encoder or cfg.name, args.context or cfg.context
    embed_video_store(
        args.samples, args.out or f"data/embeddings/video_{name}_{context}.zarr", name=name,
        weights=cfg.weights_for(name), stages=cfg.stages_for(name), seed=cfg.seed, context=context,
        batch_size=cfg.batch_size, amp=cfg.amp, clip_cfg=clip, device=device_of(params),
    )
    return 0
