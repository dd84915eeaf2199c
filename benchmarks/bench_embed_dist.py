"""embed-video throughput: one process against N torchrun ranks on the same machine, side by side.

Builds a small decoded store (random clips: the speed does not depend on the pixels), then
embeds it into a video store with `embed.embed_video_store` as one process with T torch threads,
as one process with T // N threads (one rank's share of the cores) and under `torchrun
--standalone --nproc-per-node N` (gloo, CPU), each rank with T // N threads
(AFFORDTISSUE_THREADS), and prints clips/s of each (rank 0's figure: all rows over the wall time
from the plan to the rename), the ratios and whether the three stores are byte-identical (every
file: thread counts and world sizes give the same bits).

    python benchmarks/bench_embed_dist.py [--clips 96] [--ranks 2] [--threads 2] [--encoder swin3d_t]
        [--frames 8 --size 112] [--shard-rows 16]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]

DRIVER = """
import logging, sys
from affordtissue.pipeline import embed
from affordtissue.config import ClipConfig
logging.basicConfig(level=logging.INFO, format="%(message)s")
samples, out, name, frames, size, stride, shard_rows, batch = sys.argv[1:9]
stages = {"swin3d_t": [2, 3], "r3d_18": [3, 4], "pixels": [0, 1]}[name]
embed.embed_video_store(samples, out, name=name, weights="none", stages=stages, seed=0, context="clip",
                        batch_size=int(batch), amp="none", device="cpu", shard_rows=int(shard_rows),
                        clip_cfg=ClipConfig(frames=int(frames), stride=int(stride), px=(int(size), int(size))))
"""


def write_samples(path: Path, n: int, frames: int, size: int, stride: int) -> None:
    """The parts of a decoded store embed-video reads: clips and the attributes."""
    rng = np.random.default_rng(0)
    params = {"clip": {"frames": frames, "stride": stride, "px": [size, size]}}
    with h5py.File(path, "w") as f:
        f.create_dataset("clips", data=rng.integers(0, 256, (n, frames, size, size, 3), dtype=np.uint8),
                         chunks=(1, frames, size, size, 3))
        f.attrs["params"] = json.dumps(params)
        f.attrs["code_version"] = "bench"
        f.attrs["fingerprint"] = "bench"


def files(store: Path) -> dict:
    return {str(p.relative_to(store)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(store.rglob("*")) if p.is_file()}


def run(cmd: list, env: dict) -> tuple[float, float]:
    """(clips/s the run logged, wall seconds of the whole command)."""
    t0 = time.perf_counter()
    res = subprocess.run(list(map(str, cmd)), env=env, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if res.returncode:
        sys.exit(f"{' '.join(map(str, cmd))} failed:\n{res.stderr[-3000:]}")
    m = re.findall(r"\(([\d.]+) clips/s", res.stderr)
    if len(m) != 1:
        sys.exit(f"expected one clips/s line (rank 0's), got {m}:\n{res.stderr[-3000:]}")
    return float(m[0]), wall


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", type=int, default=96)
    p.add_argument("--ranks", type=int, default=2)
    p.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)), help="threads in all")
    p.add_argument("--encoder", default="swin3d_t", choices=["swin3d_t", "r3d_18", "pixels"])
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--size", type=int, default=112)
    p.add_argument("--shard-rows", type=int, default=16)
    p.add_argument("--batch-size", type=int, default=8)
    args = p.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench-embed-dist-"))
    try:
        samples = tmp / "samples.h5"
        write_samples(samples, args.clips, args.frames, args.size, 6)
        driver = tmp / "driver.py"
        driver.write_text(DRIVER)
        common = [samples, None, args.encoder, args.frames, args.size, 6, args.shard_rows, args.batch_size]
        src = str(ROOT / "src")
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([src, os.environ.get("PYTHONPATH", "")]),
                   AFFORDTISSUE_OFFLINE="1")
        one_env = dict(env, AFFORDTISSUE_THREADS=str(args.threads), OMP_NUM_THREADS=str(args.threads))
        per_rank = max(1, args.threads // args.ranks)
        dist_env = dict(env, AFFORDTISSUE_THREADS=str(per_rank), OMP_NUM_THREADS=str(per_rank))
        one, dist = tmp / "one.zarr", tmp / "dist.zarr"
        print(f"{args.clips} clips of {args.frames}x{args.size}x{args.size}, {args.encoder} (random init, fp32), "
              f"shards of {args.shard_rows} rows, batches of {args.batch_size}; {len(os.sched_getaffinity(0))} "
              f"cores visible")
        r1, w1 = run([sys.executable, driver, *[one if a is None else a for a in common]], one_env)
        print(f"1 process x {args.threads} threads:  {r1:8.2f} clips/s  (command wall {w1:.1f} s)")
        small = tmp / "one_small.zarr"
        small_env = dict(env, AFFORDTISSUE_THREADS=str(per_rank), OMP_NUM_THREADS=str(per_rank))
        rs, ws = run([sys.executable, driver, *[small if a is None else a for a in common]], small_env)
        print(f"1 process x {per_rank} threads:  {rs:8.2f} clips/s  (command wall {ws:.1f} s; one rank's share)")
        rn, wn = run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
                      str(args.ranks), driver, *[dist if a is None else a for a in common]], dist_env)
        print(f"{args.ranks} ranks x {per_rank} threads:    {rn:8.2f} clips/s  (command wall {wn:.1f} s)")
        print(f"ratio {args.ranks} ranks / 1 process x {args.threads} threads: {rn / r1:.2f}; "
              f"/ 1 process x {per_rank} threads: {rn / rs:.2f} (ideal {args.ranks})")
        print(f"stores byte-identical (all three): {files(one) == files(dist) == files(small)}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
