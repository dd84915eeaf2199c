"""Torch threads for decoder training: 1 and 2 threads, idle and beside a busy core; and an
ablation variant's seeds one after another against `ablations.workers` processes.

Needs the default pipeline's caches (`dvc repro train` or `make run` first). Prints, in one run:

1. seconds per epoch of the default decoder's training (params.yaml, `--epochs` epochs, the
   median epoch) at each of `--threads`, on the idle machine and beside `--busy` processes that
   spin a core each (what a shared workstation or a second job does);
2. the wall time of a variant's seeds (`--variant`, `ablations.seeds`) run serially at the usable
   cores' threads (the `ablate` stage with `ablations.workers: 1`) and in `--workers` processes of
   usable cores // workers threads each, with each seed's test PCK@0.1 under both.

    python benchmarks/bench_threads.py [--epochs 4] [--threads 1 2] [--busy 1] [--variant full] [--workers 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import platform
import time
from pathlib import Path

import numpy as np
import torch

from affordtissue.config import load_params, section
from affordtissue.data.cache import load_for_params
from affordtissue.io.cores import usable_cores
from affordtissue.pipeline import ablate
from affordtissue.pipeline.train import train_decoder

ROOT = Path(__file__).resolve().parents[1]


def _spin() -> None:
    while True:
        pass


class Busy:
    """`n` processes spinning a core each while the block runs."""

    def __init__(self, n: int):
        self.n, self.procs = n, []

    def __enter__(self):
        ctx = mp.get_context("spawn")
        self.procs = [ctx.Process(target=_spin, daemon=True) for _ in range(self.n)]
        for p in self.procs:
            p.start()
        time.sleep(1.0)  # let them reach the loop
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            p.terminate()
            p.join()


def epoch_seconds(params, data, threads: int, epochs: int) -> float:
    """Median seconds per epoch of the default decoder's training at `threads` torch threads."""
    torch.set_num_threads(threads)
    train_cfg = dataclasses.replace(section(params, "train"), epochs=epochs)
    _, _, hist = train_decoder(data, params["decoder"], section(params, "model"), section(params, "loss"),
                               train_cfg, "cpu")
    return float(np.median([h["epoch_s"] for h in hist]))


def seeds_wall(params, variant: str, seeds, samples: str, stores: str, workers: int) -> tuple[float, dict]:
    """(wall seconds, {seed: test PCK@0.1}) of a variant's seeds through ablate.run_seeds."""
    torch.set_num_threads(usable_cores())
    t0 = time.perf_counter()
    per_seed = ablate.run_seeds(params, variant, seeds, samples, stores, workers)
    return time.perf_counter() - t0, {s: m["overall"]["pck@0.1"] for s, m in per_seed.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    ap.add_argument("--samples", default=str(ROOT / "data/decoded/samples.h5"))
    ap.add_argument("--stores", default=str(ROOT / "data/embeddings"))
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--busy", type=int, default=1, help="spinning processes beside the busy runs")
    ap.add_argument("--variant", default="full", help="ablation variant whose seeds part 2 runs ('' to skip)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()
    params = load_params(args.params)
    cores = usable_cores()
    print(f"# threads benchmark: {platform.processor() or platform.machine()}, capability "
          f"{torch.backends.cpu.get_cpu_capability()}, usable cores {cores}, torch {torch.__version__}\n")
    data = load_for_params(params, args.samples, args.stores)
    epoch_seconds(params, data, max(args.threads), 1)  # warm-up: oneDNN primitives, page cache

    out = {"cpu": torch.backends.cpu.get_cpu_capability(), "usable_cores": cores, "epochs": {}}
    print(f"## decoder training, s/epoch (median of {args.epochs})\n")
    print(f"| threads | idle | beside {args.busy} busy core(s) |\n|---|---|---|")
    for threads in args.threads:
        idle = epoch_seconds(params, data, threads, args.epochs)
        with Busy(args.busy):
            busy = epoch_seconds(params, data, threads, args.epochs)
        out["epochs"][threads] = {"idle": idle, "busy": busy}
        print(f"| {threads} | {idle:.2f} | {busy:.2f} |", flush=True)

    if args.variant:
        seeds = list(section(params, "ablations").seeds)
        serial_s, serial = seeds_wall(params, args.variant, seeds, args.samples, args.stores, 1)
        par_s, par = seeds_wall(params, args.variant, seeds, args.samples, args.stores, args.workers)
        out["seeds"] = {"variant": args.variant, "serial_s": serial_s, "workers": args.workers,
                        "workers_s": par_s, "serial_pck": serial, "workers_pck": par}
        print(f"\n## `{args.variant}`, seeds {seeds}: serial at {cores} threads against {args.workers} workers "
              f"at {max(1, cores // args.workers)} thread(s) each\n")
        print("| run | wall s | PCK@0.1 per seed |\n|---|---|---|")
        print(f"| serial | {serial_s:.1f} | {', '.join(f'{v:.4f}' for v in serial.values())} |")
        print(f"| {args.workers} workers | {par_s:.1f} | {', '.join(f'{v:.4f}' for v in par.values())} |")
        print(f"\nworkers / serial speed: {serial_s / par_s:.2f}x")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
