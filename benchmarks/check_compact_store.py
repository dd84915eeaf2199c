"""One-off proof that the frame store (samples.py layout "frames/2") is lossless.

Decodes the same small manifest with the OLD code (a checkout of the per-sample `clips` layout,
`--base`) and with this checkout's, each in its own process, then asserts:
1. every clip is byte-equal: the old store's `clips[i]` against this code's `read_clips` (views
   rebuilt from their records), and every other dataset (index/*, polygons, centroids,
   frame_size, frame_indices) and attribute but code_version / preprocessing / layout is equal;
2. embedding both with `--encoder` (default swin3d_t, context clip, params.yaml's
   vision_encoder settings, CPU) gives bit-identical Zarr arrays: every chunk file of every array
   has the same bytes.
It prints the store sizes (bytes per sample) and the decode wall time of each side.

    python benchmarks/check_compact_store.py --manifest ../main/data/synthetic/manifest.csv \\
        --events 24 --base ../wt-base/src [--frames 32 --stride 8 --px 224 224] [--no-embed]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
import yaml

HERE = Path(__file__).resolve().parents[1]
SRC = HERE / "src"
CLI = "import sys; from affordtissue.cli import main; sys.exit(main(sys.argv[1:]))"
CHANGED_ATTRS = {"code_version", "preprocessing", "layout"}


def run_cli(src: Path, args: list[str]) -> float:
    env = {**os.environ, "PYTHONPATH": str(src), "AFFORDTISSUE_OFFLINE": "1", "HF_HUB_OFFLINE": "1"}
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", CLI, *args], check=True, env=env, cwd=HERE)
    return time.perf_counter() - t


def subset_manifest(manifest: Path, n: int, out: Path) -> int:
    """Every k-th event of the manifest (all splits kept), paths made absolute."""
    sys.path.insert(0, str(SRC))
    from affordtissue.data.manifest import load_manifest, write_manifest

    events = load_manifest(manifest)
    keep = events[:: max(1, len(events) // n)][:n]
    write_manifest(keep, out)
    return len(keep)


def compare_stores(old: Path, new: Path) -> int:
    from affordtissue.data.samples import LAYOUT, read_clips

    with h5py.File(old, "r") as fo, h5py.File(new, "r") as fn:
        assert "clips" in fo and "layout" not in fo.attrs, f"{old}: not an old-layout store"
        assert fn.attrs["layout"] == LAYOUT
        n = len(fo["clips"])
        names = ["polygons", "centroids", "frame_size", "frame_indices",
                 *(f"index/{k}" for k in fo["index"])]
        assert sorted(fn["index"]) == sorted(fo["index"]), "index columns differ"
        for k in names:
            a, b = fo[k][:], fn[k][:]
            assert a.dtype == b.dtype and a.shape == b.shape and (a == b).all(), f"dataset {k} differs"
        ao, an = dict(fo.attrs), dict(fn.attrs)
        assert set(ao) | {"layout"} == set(an), f"attrs differ: {set(ao) ^ set(an)}"
        for k in set(ao) - CHANGED_ATTRS:
            assert ao[k] == an[k], f"attr {k} differs"
        step = 64
        for s in range(0, n, step):
            a, b = fo["clips"][s:s + step], read_clips(new, s, s + step)
            assert a.shape == b.shape and a.dtype == b.dtype, f"rows {s}: {a.shape} vs {b.shape}"
            bad = np.flatnonzero((a != b).reshape(len(a), -1).any(1))
            assert not len(bad), f"clip rows {[s + int(i) for i in bad]} differ"
        return n


def compare_zarr(a: Path, b: Path) -> tuple[int, int]:
    """(arrays, chunk files) compared; every chunk file's bytes equal, same chunk files."""
    def chunks(root):
        return {p.relative_to(root).as_posix(): p for p in root.rglob("*")
                if p.is_file() and p.name != "zarr.json" and p.name.startswith("c")}
    ca, cb = chunks(a), chunks(b)
    assert set(ca) == set(cb), f"chunk files differ: {sorted(set(ca) ^ set(cb))[:5]}"
    for k in sorted(ca):
        assert ca[k].read_bytes() == cb[k].read_bytes(), f"{k}: chunk bytes differ"
    arrays = {p.parent for p in a.rglob("zarr.json") if json.loads(p.read_text()).get("node_type") == "array"}
    for p in arrays:  # array metadata (shape, dtype, chunking, codecs) equal too
        ma, mb = (json.loads((r / p.relative_to(a) / "zarr.json").read_text()) for r in (a, b))
        ma.pop("attributes", None), mb.pop("attributes", None)
        assert ma == mb, f"{p.relative_to(a)}: array metadata differ"
    return len(arrays), len(ca)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--manifest", required=True)
    ap.add_argument("--events", type=int, default=24, help="events taken from the manifest (every k-th)")
    ap.add_argument("--base", required=True, help="src folder of the old-layout checkout")
    ap.add_argument("--params", default=str(HERE / "params.yaml"))
    ap.add_argument("--frames", type=int), ap.add_argument("--stride", type=int)
    ap.add_argument("--px", type=int, nargs=2)
    ap.add_argument("--encoder", default="swin3d_t")
    ap.add_argument("--no-embed", action="store_true")
    ap.add_argument("--work", help="keep the stores here (default: a temporary folder)")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(SRC))
    manifest = Path(args.manifest).resolve()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.work or tmp)
        work.mkdir(parents=True, exist_ok=True)
        params = yaml.safe_load(Path(args.params).read_text())
        params["data"]["root"] = str(manifest.parent)
        params["device"] = "cpu"
        for k in ("frames", "stride", "px"):
            if getattr(args, k) is not None:
                params["clip"][k] = getattr(args, k)
        (work / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
        n_ev = subset_manifest(manifest, args.events, work / "manifest.csv")
        sides = {"old": Path(args.base).resolve(), "new": SRC}
        secs = {}
        for side, src in sides.items():
            secs[side] = run_cli(src, ["decode", "--params", str(work / "params.yaml"), "--manifest",
                                       str(work / "manifest.csv"), "--out", str(work / f"{side}.h5")])
        n = compare_stores(work / "old.h5", work / "new.h5")
        c = params["clip"]
        print(f"check_compact_store: {n_ev} events of {manifest}, {n} samples, clip {c['frames']}x{c['stride']} "
              f"-> {tuple(c['px'])}")
        for side in sides:
            size = (work / f"{side}.h5").stat().st_size
            print(f"  {side}: {size:,} bytes ({size / n:,.0f} per sample), decode {secs[side]:.1f} s (process wall)")
        print(f"  clips byte-equal: {n} rows; every other dataset and attribute equal")
        if not args.no_embed:
            for side, src in sides.items():
                secs[side] = run_cli(src, ["embed-video", "--params", str(work / "params.yaml"), "--samples",
                                           str(work / f"{side}.h5"), "--encoder", args.encoder, "--context", "clip",
                                           "--out", str(work / f"{side}.zarr")])
            arrays, files = compare_zarr(work / "old.zarr", work / "new.zarr")
            print(f"  {args.encoder} embeddings bit-identical: {arrays} arrays, {files} chunk files "
                  f"(embed {secs['old']:.1f} s old, {secs['new']:.1f} s new)")
    print("check_compact_store: ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
