"""How the pipeline scales with the number of cases: time, bytes on disk and peak RSS per stage.

Runs the synthetic benchmark at `--factors` x `--base-cases` cases (default 1x, 4x and 16x the
default 40) through the real stage entry points (stages/*.py), each stage in a fresh process:

    synthesize -> decode -> embed-text -> embed-video (swin3d_t, clip) -> train (streamed)

and prints, per stage and scale: seconds, bytes on disk per decoded sample, and the stage's peak
resident memory (the child's ru_maxrss from os.wait4). Training runs `--epochs` epochs with the
cache streamed from the store (`cache.memory_budget_mb` set below the cache's size), the mode
whose memory must not grow with N. It then fits the growth exponent b of each figure against the
number of samples N (figure ~ N^b: least squares on the logs; b <= 1.1 is linear time, b ~ 0 is
flat memory) and projects each stage to the paper's 15,638 clips at the paper's clip (32 frames
of 224x224 at stride 8, 100 epochs) from the per-sample rates measured on a small run at that
clip (`--paper-cases`), on this machine's device (`--device`, default auto: CUDA when present).

    python benchmarks/bench_scale.py [--base-cases 40] [--factors 1 4 16] [--epochs 2]
                                     [--paper-cases 2] [--work DIR] [--keep]
                                     [--window-shards W] [--prefetch-shards P]

Streamed training holds at most 2 x window + prefetch + 1 shards of the store (cache.window_shards,
cache.prefetch_shards: the window being finished, the next one's shards a batch straddling the two
needs, the read-ahead queue and the shard being read); a training split spanning fewer shards holds
less, so peak RSS is flat in N from the scale whose split reaches that bound (printed per scale).

Synthesizing dominates the wall time at 16x (about 2.5 s a case here); the figures of interest
are decode, embed and train. `--json` writes every measurement.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
PAPER_CLIPS = 15638
PAPER_EPOCHS = 100
STAGES = ("synthesize", "decode", "embed_text", "embed_video", "train")


def run_stage(name: str, args: list[str], env: dict) -> dict:
    """Run `stages/<name>.py args` in a fresh process: wall seconds and its peak RSS (MiB)."""
    cmd = [sys.executable, str(ROOT / "stages" / f"{name}.py"), *args]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    seconds = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        sys.stderr.write(out.decode(errors="replace")[-4000:])
        raise SystemExit(f"bench_scale: stage {name} failed (exit {code}): {' '.join(cmd)}")
    rss_mib = usage.ru_maxrss / 1024 if sys.platform != "darwin" else usage.ru_maxrss / 2**20
    return {"seconds": round(seconds, 2), "peak_rss_mib": round(rss_mib, 1)}


def du(path: Path) -> int:
    path = Path(path)
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def samples_in(store: Path) -> int:
    import h5py

    with h5py.File(store, "r") as f:
        return int(f["index/sample_id"].shape[0])


def cache_mib(store: Path) -> float:
    """The float32 size of a video store's arrays (what the in-memory cache would hold)."""
    import zarr

    g = zarr.open_group(str(store), mode="r")
    return sum(int(np.prod(a.shape)) * 4 for name, a in g.arrays() if name.startswith("stage")) / 2**20


def scale_run(work: Path, params: dict, overrides: dict, epochs: int, env: dict, streamed: bool) -> dict:
    """One scale: every stage in order; per-stage figures and the decoded sample count."""
    from affordtissue.config import apply_overrides

    work.mkdir(parents=True, exist_ok=True)
    data = work / "synthetic"
    p = apply_overrides(params, {**overrides, "data.input": str(data / "index.csv"),
                                 "data.root": str(data), "train.epochs": epochs})
    pfile = work / "params.yaml"
    pfile.write_text(yaml.safe_dump(p, sort_keys=False))
    samples, emb = work / "decoded" / "samples.h5", work / "embeddings"
    video = emb / "video_swin3d_t_clip.zarr"
    out, P = {}, ["--params", str(pfile)]
    out["synthesize"] = run_stage("synthesize", [*P, "--out", str(data)], env)
    out["import"] = run_stage("import", [*P, "--out", str(work / "imported"), "--figures", str(work / "figures")], env)
    out["decode"] = run_stage("decode", [*P, "--manifest", str(work / "imported" / "manifest.csv"), "--out", str(samples)], env)
    out["embed_text"] = run_stage("embed_text", [*P, "--out-dir", str(emb / "text")], env)
    out["embed_video"] = run_stage("embed_video", [*P, "--samples", str(samples), "--encoder", "swin3d_t",
                                                   "--context", "clip", "--out", str(video)], env)
    n = samples_in(samples)
    cache = cache_mib(video)
    if streamed:  # a budget below the cache: the streamed path, whose memory must not grow with N
        p = apply_overrides(p, {"cache.memory_budget_mb": max(1, int(cache / 4))})
        pfile.write_text(yaml.safe_dump(p, sort_keys=False))
    out["train"] = run_stage("train", [*P, "--samples", str(samples), "--stores", str(emb),
                                       "--out", str(work / "model.safetensors"), "--live", ""], env)
    out["synthesize"]["bytes_per_sample"] = round(du(data) / n)
    out["decode"]["bytes_per_sample"] = round(du(samples) / n)
    out["embed_video"]["bytes_per_sample"] = round(du(video) / n)
    out["embed_text"]["bytes_per_sample"] = round(du(emb / "text") / n)
    out["train"]["bytes_per_sample"] = 0
    rows = _train_rows(samples)
    shard_rows = _shard_rows(video)
    bound = 2 * int(p["cache"]["window_shards"]) + int(p["cache"]["prefetch_shards"]) + 1
    return {"samples": n, "cache_float32_mib": round(cache, 1), "stages": out,
            "train_samples": len(rows), "train_shards": len(np.unique(rows // shard_rows)),
            "shards_held_at_most": bound}


def _train_rows(samples: Path) -> np.ndarray:
    import h5py

    with h5py.File(samples, "r") as f:
        split = f["index/split"][:]
    return np.flatnonzero([(s.decode() if isinstance(s, bytes) else s) == "train" for s in split])


def _shard_rows(store: Path) -> int:
    import zarr

    a = zarr.open_group(str(store), mode="r")["stage2"]
    return int((a.shards or a.chunks)[0])


def exponent(ns, values) -> float:
    """b of values ~ a * N^b (least squares on the logs)."""
    x, y = np.log(np.asarray(ns, float)), np.log(np.maximum(np.asarray(values, float), 1e-9))
    return float(np.polyfit(x, y, 1)[0])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    ap.add_argument("--base-cases", type=int, default=None, help="default: params synth.cases")
    ap.add_argument("--factors", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--epochs", type=int, default=2, help="training epochs per scale (rates, not accuracy)")
    ap.add_argument("--paper-cases", type=int, default=2, help="cases of the paper-clip run (0: skip it)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--in-memory", action="store_true", help="train from memory instead of streaming")
    ap.add_argument("--window-shards", type=int, default=None, help="cache.window_shards (default: params)")
    ap.add_argument("--prefetch-shards", type=int, default=None, help="cache.prefetch_shards (default: params)")
    ap.add_argument("--work", default=None, help="work folder (default: a temporary one, removed)")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    ap.add_argument("--json", default=None, help="write every measurement here")
    args = ap.parse_args()

    from affordtissue.config import load_params

    params = load_params(args.params)
    base = args.base_cases or int(params["synth"]["cases"])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")])}
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="affordtissue-scale-"))
    common = {"device": args.device}
    for key, v in (("cache.window_shards", args.window_shards), ("cache.prefetch_shards", args.prefetch_shards)):
        if v is not None:
            common[key] = v

    import torch

    dev = "cuda: " + torch.cuda.get_device_name(0) if torch.cuda.is_available() and args.device != "cpu" else \
        f"cpu: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch capability " \
        f"{torch.backends.cpu.get_cpu_capability()}"
    print(f"bench_scale: {dev}; base {base} cases x {args.factors}; {args.epochs} training epochs; "
          f"train {'in memory' if args.in_memory else 'streamed'}; work {work}")
    results = {"device": dev, "base_cases": base, "factors": args.factors, "epochs": args.epochs, "scales": {}}
    try:
        for k in args.factors:
            t0 = time.perf_counter()
            r = scale_run(work / f"x{k}", params, {**common, "synth.cases": base * k}, args.epochs, env,
                          streamed=not args.in_memory)
            results["scales"][k] = r
            print(f"\n{k}x = {base * k} cases: {r['samples']} samples ({r['train_samples']} train), "
                  f"float32 cache {r['cache_float32_mib']:.0f} MiB ({time.perf_counter() - t0:.0f} s)")
            for s in STAGES:
                f = r["stages"][s]
                print(f"  {s:12s} {f['seconds']:8.1f} s  {f['bytes_per_sample']:>9,d} B/sample  "
                      f"peak RSS {f['peak_rss_mib']:7.0f} MiB")
            if not args.in_memory:
                print(f"  streamed training holds at most {r['shards_held_at_most']} shards (2 x window + prefetch + "
                      f"1); the training split spans {r['train_shards']}: bound "
                      f"{'reached' if r['train_shards'] >= r['shards_held_at_most'] else 'NOT reached (fewer shards)'}")
            if not args.keep and k != args.factors[-1]:
                shutil.rmtree(work / f"x{k}" / "synthetic", ignore_errors=True)
        ns = [results["scales"][k]["samples"] for k in args.factors]
        print("\ngrowth exponents against N (time ~ N^b, peak RSS ~ N^b; target: time b <= 1.1, RSS b ~ 0),"
              " over every scale and over the last two (where fixed start-up costs and buffers that fill"
              " up with the first rows weigh least):")
        results["exponents"] = {}
        for s in STAGES:
            per = [results["scales"][k]["stages"][s] for k in args.factors]
            fit = {}
            for name, sl in (("all", slice(None)), ("last two", slice(-2, None))):
                n_, p_ = ns[sl], per[sl]
                fit[name] = (exponent(n_, [p["seconds"] for p in p_]), exponent(n_, [p["peak_rss_mib"] for p in p_])) \
                    if len(n_) > 1 else (math.nan, math.nan)
            results["exponents"][s] = {k: {"time": round(v[0], 3), "peak_rss": round(v[1], 3)} for k, v in fit.items()}
            print(f"  {s:12s} time b = {fit['all'][0]:5.2f} ({fit['last two'][0]:5.2f})   "
                  f"peak RSS b = {fit['all'][1]:5.2f} ({fit['last two'][1]:5.2f})")
        if args.paper_cases:
            # The paper preset's clip and output (presets/paper.yaml: model.patch 4 on 14x14 tokens
            # gives a 56x56 heatmap); encoders stay seeded random init (no download here).
            paper = {"clip.frames": 32, "clip.stride": 8, "clip.px": [224, 224], "model.patch": 4,
                     "targets.px": [56, 56], "synth.cases": args.paper_cases}
            r = scale_run(work / "paper", params, {**common, **paper}, 1, env, streamed=not args.in_memory)
            results["paper_clip"] = r
            n = r["samples"]
            per_clip = n / max(1, _events(work / "paper"))
            print(f"\npaper clip (32x224x224, stride 8), {args.paper_cases} cases: {n} samples "
                  f"({per_clip:.1f} per clip)")
            print(f"projection to the paper's {PAPER_CLIPS:,} clips ({PAPER_CLIPS * per_clip:,.0f} samples at "
                  f"this sampling; train {PAPER_EPOCHS} epochs), from the measured per-sample rates:")
            total = PAPER_CLIPS * per_clip
            proj = {}
            for s in ("decode", "embed_video", "train"):
                f = r["stages"][s]
                rate = f["seconds"] / n
                sec = rate * total * (PAPER_EPOCHS if s == "train" else 1)
                disk = f["bytes_per_sample"] * total
                proj[s] = {"s_per_sample": rate, "hours": sec / 3600, "disk_gb": disk / 1e9}
                print(f"  {s:12s} {rate * 1000:8.1f} ms/sample{'/epoch' if s == 'train' else ''}  -> "
                      f"{sec / 3600:8.1f} h  {disk / 1e9:8.1f} GB on disk")
            results["projection"] = proj
    finally:
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=1, default=str))
        if not args.keep and not args.work:
            shutil.rmtree(work, ignore_errors=True)
    return 0


def _events(work: Path) -> int:
    import csv

    with open(work / "imported" / "manifest.csv", newline="") as f:
        return sum(1 for _ in csv.DictReader(f))


if __name__ == "__main__":
    sys.exit(main())
