"""`affordtissue fetch-weights`: download every pretrained weight the params name, once.

On a connected machine this fills the two caches the encoders read:

- torchvision video weights (vision_encoder.weights: KINETICS400_V1 for swin3d_t / r3d_18),
  hash-checked, into torch.hub.get_dir()/checkpoints (TORCH_HOME/hub/checkpoints);
- the SigLIP 2 text model (text_encoder.siglip2_model at text_encoder.siglip2_revision) when
  text_encoder.name is siglip2 or stores.text lists siglip2, into the Hugging Face cache
  (HF_HUB_CACHE, or HF_HOME/hub), loaded once through the same code as the embed stage so a
  later offline load finds every file it needs.

For a machine without internet, copy those folders there and set AFFORDTISSUE_OFFLINE=1. With
the switch already on, this command only checks that the caches hold everything.

The params file is read with yaml.safe_load and plain dict access (no typed config), so the
command works across config changes.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import yaml

log = logging.getLogger(__name__)

TORCHVISION_ENCODERS = ("swin3d_t", "r3d_18")


def wanted(params: dict) -> list[dict]:
    """What the params name: [{"kind": "torchvision", "encoder", "weights"} | {"kind": "siglip2",
    "model", "revision"}], in that order, without duplicates."""
    from .encoders.video import _torchvision

    ve = params.get("vision_encoder") or {}
    stores = params.get("stores") or {}
    video_stores = stores.get("video") or {}
    names = [ve.get("name")] + [(v or {}).get("encoder") for v in video_stores.values() if isinstance(v, dict)]
    weights = ve.get("weights", "none")
    per_encoder = dict(weights) if isinstance(weights, dict) else {n: weights for n in names if n}
    out = []
    for enc in TORCHVISION_ENCODERS:
        w = str(per_encoder.get(enc, "none"))
        if w in _torchvision(enc)[1].__members__:
            out.append({"kind": "torchvision", "encoder": enc, "weights": w})
    te = params.get("text_encoder") or {}
    if te.get("name") == "siglip2" or "siglip2" in (stores.get("text") or []):
        model = te.get("siglip2_model") or "google/siglip2-so400m-patch14-384"
        revision = te.get("siglip2_revision")
        out.append({"kind": "siglip2", "model": str(model), "revision": str(revision) if revision else None})
    return out


def fetch(item: dict, progress: bool = True) -> dict:
    """Download (or, offline, find) one item of `wanted`; returns it with "path" and details."""
    from .encoders import file_sha256

    if item["kind"] == "torchvision":
        from .encoders.video import fetch_torchvision_weights

        path = fetch_torchvision_weights(item["encoder"], item["weights"], progress=progress)
        return {**item, "path": str(path), "sha256": file_sha256(path), "cache": str(path.parent)}
    from .encoders.text import hf_cache_dir, load_siglip2

    if Path(item["model"]).is_dir():
        return {**item, "path": str(Path(item["model"])), "note": "local folder: nothing to fetch"}
    enc = load_siglip2(item["model"], "cpu", revision=item["revision"])
    commit = enc.info["revision"]
    folder = hf_cache_dir() / f"models--{item['model'].replace('/', '--')}" / "snapshots" / commit
    return {**item, "path": str(folder), "commit": commit, "sha256": enc.info["weights_sha256"],
            "files": enc.info["weight_files"], "cache": str(hf_cache_dir())}


def describe(r: dict) -> str:
    if r["kind"] == "torchvision":
        return f"{r['encoder']} {r['weights']} -> {r['path']} (sha256 {r['sha256'][:16]}...)"
    if "note" in r:
        return f"siglip2 {r['model']} -> {r['path']} ({r['note']})"
    return (f"siglip2 {r['model']} @ {r['revision'] or 'default branch'} (commit {r['commit']}) -> {r['path']} "
            f"({', '.join(r['files'])}; sha256 {r['sha256'][:16]}...)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--quiet", action="store_true", help="no download progress bars")


def run(args) -> int:
    from .encoders import offline, offline_reason

    params = yaml.safe_load(Path(args.params).read_text()) or {}
    items = wanted(params)
    if not items:
        print(f"{args.params}: no pretrained weights named (vision_encoder.weights are files or none, "
              f"no siglip2 text encoder): nothing to fetch")
        return 0
    if offline():
        print(f"{offline_reason()}: checking the caches only")
    caches = []
    for item in items:
        r = fetch(item, progress=not args.quiet)
        print(describe(r), flush=True)
        if r.get("cache") and r["cache"] not in caches:
            caches.append(r["cache"])
    if caches:
        print("for a machine without internet: copy " + " and ".join(caches)
              + " to the same places there (or point TORCH_HOME / HF_HUB_CACHE at the copies) "
                "and set AFFORDTISSUE_OFFLINE=1")
    return 0
