"""Streamed training (cache.StreamedData) vs the in-memory cache, on the same stand-in stores.

Builds, under --work, a decoded index of N rows (the index, polygons and frame sizes that
training reads; no clips: nothing here decodes video) and a verified video store of random
float16 features at the default shapes (swin3d_t stages 2 and 3 at 112 px: (384, 14, 14) and
(768, 7, 7), shards of 128 rows, stores.create_video_store), at N and 4N rows, plus a text store
(encoders.text, the `none` encoder's table: no model needed). Then prints, in one run:

1. in-memory vs streamed epoch rate on the N store (the median `epoch_s` of `--epochs` epochs of
   train.train_decoder with the default params; target: streamed >= 0.5x in-memory);
2. the peak RSS (os.wait4 ru_maxrss, and the child's own VmHWM) of one streamed training epoch
   in a fresh subprocess at N and 4N rows, and of the in-memory path at N for contrast (target:
   streamed flat in N). These run first, before this process loads a cache: ru_maxrss counts
   the pages of the parent a child was forked from.

    python benchmarks/bench_stream.py --work /tmp/bench_stream [--n 1248] [--epochs 2] [--only rate|rss]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from affordtissue.config import cache_sections

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

SHAPES = {"stage2": (384, 14, 14), "stage3": (768, 7, 7)}
STREAM_MB, MEMORY_MB = 1.0, 1e6


def params_for(budget_mb: float, epochs: int) -> dict:
    from affordtissue.config import apply_overrides, load_params

    return apply_overrides(load_params(ROOT / "params.yaml"), {
        "cache.memory_budget_mb": budget_mb, "train.epochs": epochs, "device": "cpu",
        "text_encoder.name": "none", "vision_encoder.name": "swin3d_t", "vision_encoder.context": "clip"})


def write_index(path: Path, n: int, params, seed: int = 0) -> str:
    """A decoded index of n rows (samples.py layout without clips): 60% train (views 0 and 1),
    10% val, 30% test, recording `params`' decode sections as decode does. Returns its fingerprint."""
    from dataclasses import asdict

    import h5py

    from affordtissue.config import DECODE_SECTIONS
    from affordtissue.constants import PAIR_NAMES
    from affordtissue.data.compat import jsonable
    from affordtissue.data.samples import INT_COLUMNS, LAYOUT, STR_COLUMNS, fingerprint

    rng = np.random.default_rng(seed)
    u = np.arange(n) / n
    split = np.where(u < 0.6, "train", np.where(u < 0.7, "val", "test"))
    view = np.where(split == "train", np.arange(n) % 2, 0)
    ids = [f"s{i:06d}" for i in range(n)]
    H, W = 240, 426
    c = np.stack([rng.uniform(40, W - 40, n), rng.uniform(30, H - 30, n)], 1)
    r = rng.uniform(8, 30, (n, 1, 1))
    ang = np.linspace(0, 2 * np.pi, 4, endpoint=False)[None, :, None]
    polys = (c[:, None, :] + r * np.concatenate([np.cos(ang), np.sin(ang)], 2)).astype(np.float32)
    fp = fingerprint(ids, {"bench": "stream", "n": n})
    with h5py.File(path, "w") as f:
        g = f.create_group("index")
        cols = {"sample_id": ids, "event_id": [f"e{i // 8}" for i in range(n)],
                "case_id": [f"c{i // 64}" for i in range(n)], "source": ["bench"] * n,
                "tool": ["hook"] * n, "action": ["dissect"] * n, "split": list(split), "aug": [""] * n}
        for k in STR_COLUMNS:
            g.create_dataset(k, data=np.array(cols[k], dtype=object), dtype=h5py.string_dtype())
        ints = {"pair": rng.integers(0, len(PAIR_NAMES), n), "view": view, "t0": np.arange(n) % 50 + 20,
                "onset": np.full(n, 80), "first_frame": np.zeros(n, int)}
        for k in INT_COLUMNS:
            g.create_dataset(k, data=np.asarray(ints[k], np.int64))
        f["polygons"], f["centroids"] = polys, polys.mean(1)
        f["frame_size"] = np.tile(np.array([H, W], np.int32), (n, 1))
        f["frame_indices"] = np.zeros((n, 8), np.int32)
        decoded = jsonable({name: asdict(getattr(params, name)) for name in DECODE_SECTIONS})
        f.attrs.update({"layout": LAYOUT, "params": json.dumps(decoded), "code_version": "bench", "fingerprint": fp,
                        "event_fps": json.dumps({f"e{i}": 25.0 for i in range(n // 8 + 1)})})
    return fp


def write_video_store(path: Path, n: int, attrs: dict, seed: int = 0) -> None:
    """A complete, verified video store of random float16 features at SHAPES, built as embed
    builds one: at `<path>.partial`, a checksum record per block, then store_build.finish_build."""
    from affordtissue.data.store_build import finish_build
    from affordtissue.data.stores import create_video_store, partial_path, record_block

    work = partial_path(path)
    g = create_video_store(work, n, SHAPES, attrs)
    rows = int(g.attrs["shard_rows"])
    rng = np.random.default_rng(seed)
    for start in range(0, n, rows):
        stop = min(n, start + rows)
        for k, sh in SHAPES.items():
            g[k][start:stop] = rng.standard_normal((stop - start, *sh), np.float32).astype(np.float16)
        g["written"][start:stop] = True
        record_block(g, work, start // rows, [*SHAPES, "written"])
    finish_build(Path(path), work, [*SHAPES, "written"], -(-n // rows))


def build(work: Path, n: int) -> tuple[Path, Path]:
    """(samples, stores folder) of n rows under work/n<n>, built once."""
    from dataclasses import asdict

    from affordtissue.config import section
    from affordtissue.data.compat import video_expectation
    from affordtissue.pipeline.embed import embed_text_store

    d = work / f"n{n}"
    samples, stores = d / "samples.h5", d / "embeddings"
    if (d / "done").exists():
        return samples, stores
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    params = params_for(MEMORY_MB, 1)
    fp = write_index(samples, n, params)
    attrs = {**video_expectation(params.vision_encoder, params.clip, "swin3d_t", "clip"), "fingerprint": fp, "amp": "none",
             "code_version": "bench"}
    write_video_store(stores / "video_swin3d_t_clip.zarr", n, attrs)
    embed_text_store(stores / "text" / "none.zarr", **{**asdict(section(params, "text_encoder")), "name": "none"})
    (d / "done").write_text("")
    print(f"built {n} rows in {time.perf_counter() - t0:.1f} s: {stores}", flush=True)
    return samples, stores


def train_once(samples, stores, budget_mb: float, epochs: int) -> dict:
    import torch

    from affordtissue.config import section
    from affordtissue.data.cache import load_cache
    from affordtissue.pipeline.train import train_decoder

    params = params_for(budget_mb, epochs)
    t0 = time.perf_counter()
    data = load_cache(samples, stores, **cache_sections(params))
    load_s = time.perf_counter() - t0
    _, _, hist = train_decoder(data, params["decoder"], section(params, "model"), section(params, "loss"),
                               section(params, "train"), torch.device("cpu"))
    return {"streamed": data.streamed, "load_s": load_s, "epoch_s": [h["epoch_s"] for h in hist],
            "train_rows": int(len(data.index.select("train", views=True)))}


def vm_hwm_mb() -> float:
    """This process's peak RSS since exec (VmHWM; ru_maxrss also counts the forked parent's pages)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def child(args) -> None:
    import torch

    torch.set_num_threads(args.threads)
    out = train_once(args.samples, args.stores, args.budget, args.epochs)
    print(json.dumps({**out, "vm_hwm_mb": vm_hwm_mb()}))


def peak_rss(samples, stores, budget_mb: float, epochs: int, threads: int) -> tuple[float, dict]:
    """(peak RSS in MB, child's result) of one training run in a fresh process."""
    cmd = [sys.executable, __file__, "--child", "--samples", str(samples), "--stores", str(stores),
           "--budget", str(budget_mb), "--epochs", str(epochs), "--threads", str(threads)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    if status != 0:
        raise RuntimeError(f"child failed ({status}): {' '.join(cmd)}")
    return usage.ru_maxrss / 1024, json.loads(out.decode().strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/affordtissue_bench_stream"))
    ap.add_argument("--n", type=int, default=1248, help="rows of the N store (default: the benchmark's 1,248)")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--only", choices=("rate", "rss"), help="one half of the benchmark")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--samples", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--stores", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--budget", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)
    s1, st1 = build(args.work, args.n)
    s4, st4 = build(args.work, 4 * args.n)
    print(f"{args.threads} torch threads, {os.cpu_count()} CPUs; store shapes {SHAPES}, shards of 128 rows", flush=True)
    if args.only != "rate":
        # First, while this process holds no cache: ru_maxrss counts the pages of the parent a
        # child was forked from (VmHWM, printed beside it, starts at exec).
        rss = {}
        for label, samples, stores, budget in (("streamed N", s1, st1, STREAM_MB), ("streamed 4N", s4, st4, STREAM_MB),
                                               ("in memory N", s1, st1, MEMORY_MB)):
            rss[label], res = peak_rss(samples, stores, budget, 1, args.threads)
            print(f"peak RSS, one training epoch in a fresh process, {label:12s} ({res['train_rows']:5d} training "
                  f"rows): ru_maxrss {rss[label]:6.0f} MB, VmHWM {res['vm_hwm_mb']:6.0f} MB", flush=True)
        print(f"streamed peak RSS 4N / N: {rss['streamed 4N'] / rss['streamed N']:.2f} (flat: ~1.0)", flush=True)
    if args.only != "rss":
        import torch

        torch.set_num_threads(args.threads)
        mem = train_once(s1, st1, MEMORY_MB, args.epochs)
        st = train_once(s1, st1, STREAM_MB, args.epochs)
        assert not mem["streamed"] and st["streamed"]
        em, es = float(np.median(mem["epoch_s"])), float(np.median(st["epoch_s"]))
        print(f"N={args.n} ({mem['train_rows']} training rows), median of {args.epochs} epochs:")
        print(f"  in memory: {em:7.2f} s/epoch  ({mem['train_rows'] / em:7.1f} samples/s; load {mem['load_s']:.1f} s)")
        print(f"  streamed:  {es:7.2f} s/epoch  ({st['train_rows'] / es:7.1f} samples/s; open {st['load_s']:.1f} s)")
        print(f"  streamed / in-memory epoch rate: {em / es:.2f}x (target >= 0.5x)")

if __name__ == "__main__":
    main()
