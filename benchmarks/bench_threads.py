"""Torch threads for decoder training: the thread levers side by side, idle and beside a busy
core; and an ablation variant's seeds one after another against `ablations.workers` processes.

Needs the default pipeline's caches (`dvc repro train` or `make run` first; `--samples` and
`--stores` name others). Prints, in one run:

1. seconds per epoch of the default decoder's training (params.yaml, `--epochs` epochs after one
   warm-up epoch, the median epoch) for each of `--levers`, on the idle machine and beside
   `--busy` processes that spin a core each (what a shared workstation or a second job does).
   Each lever runs in a fresh process (OpenMP reads its environment when torch loads it), the
   busy one started while the spinners run, and the levers alternate round by round:
   - `main`: the usable cores' threads and OpenMP's own wait policy (torch imported before the
     package: what the package did before it set the wait policy);
   - `default`: what the package does now (`affordtissue` imported first: io/cores.py);
   - `threads1`: 1 thread (`AFFORDTISSUE_THREADS=1`);
   - `passive`: `OMP_WAIT_POLICY=PASSIVE` (libgomp: spin count 0; its default spins 300,000
     times before it sleeps), the usable cores' threads;
   - `spin10k`: `GOMP_SPINCOUNT=10000`, a short spin, the usable cores' threads;
   - `load`: threads = usable cores less the cores other processes kept busy over 0.2 s of
     /proc/stat at start (1 beside a busy core here), OpenMP's own wait policy.
   Each lever's loss history is compared with `main`'s: a lever that changes the thread count
   changes the sums (oneDNN's order), and with them the metrics.
2. the wall time of a variant's seeds (`--variant`, `ablations.seeds`) run serially at the usable
   cores' threads (the `ablate` stage with `ablations.workers: 1`) and in `--workers` processes of
   usable cores // workers threads each, with each seed's test PCK@0.1 under both.

    python benchmarks/bench_threads.py [--epochs 4] [--levers main default threads1 passive spin10k load]
        [--rounds 1] [--busy 1] [--variant full] [--workers 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import multiprocessing as mp
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from affordtissue.config import cache_sections

ROOT = Path(__file__).resolve().parents[1]
# lever: (environment it adds, whether the package is imported before torch)
LEVERS = {
    "main": ({}, False),
    "default": ({}, True),
    "threads1": ({"AFFORDTISSUE_THREADS": "1"}, False),
    "passive": ({"OMP_WAIT_POLICY": "PASSIVE"}, False),
    "spin10k": ({"GOMP_SPINCOUNT": "10000"}, False),
    "load": ({}, False),
}
OMP_VARS = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "OMP_NUM_THREADS", "AFFORDTISSUE_THREADS")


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


def busy_cores(seconds: float = 0.2) -> float:
    """Cores kept busy over `seconds` (/proc/stat, all CPUs; this process sleeps meanwhile)."""
    def sample():
        f = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
        return sum(f), f[3] + f[4]  # total, idle + iowait

    (t0, i0), _, (t1, i1) = sample(), time.sleep(seconds), sample()
    return (os.cpu_count() or 1) * (1 - (i1 - i0) / max(1, t1 - t0))


def epoch_seconds(params, data, threads: int | None, epochs: int) -> tuple[float, list]:
    """(median seconds per epoch, the loss history) of the default decoder's training at
    `threads` torch threads (None: as set)."""
    import numpy as np
    import torch

    from affordtissue.config import section
    from affordtissue.pipeline.train import train_decoder

    if threads:
        torch.set_num_threads(threads)
    train_cfg = dataclasses.replace(section(params, "train"), epochs=epochs)
    _, _, hist = train_decoder(data, params["decoder"], section(params, "model"), section(params, "loss"),
                               train_cfg, "cpu")
    losses = [{k: v for k, v in h.items() if k not in ("epoch_s", "best", "lr")} for h in hist]
    return float(np.median([h["epoch_s"] for h in hist])), losses


def worker(args) -> None:
    """One lever in this fresh process: one JSON line (s/epoch, threads, loss-history digest)."""
    package_first = LEVERS[args.worker][1]
    given = {k: os.environ[k] for k in OMP_VARS if os.environ.get(k)}
    if package_first:
        import affordtissue  # noqa: F401  (the package sets OpenMP's environment before torch loads)
    threads = None
    if args.worker == "load":
        threads = max(1, len(os.sched_getaffinity(0)) - round(busy_cores()))
    import torch  # OpenMP (libgomp) reads its environment now
    omp = {k: os.environ[k] for k in OMP_VARS if os.environ.get(k)}

    from affordtissue.config import load_params
    from affordtissue.data.cache import load_cache
    from affordtissue.io.cores import process_threads

    threads = threads or process_threads()
    params = load_params(args.params)
    data = load_cache(args.samples, args.stores, **cache_sections(params))
    epoch_seconds(params, data, threads, 1)  # warm-up: oneDNN primitives, page cache
    s, losses = epoch_seconds(params, data, threads, args.epochs)
    digest = hashlib.sha256(json.dumps(losses, sort_keys=True).encode()).hexdigest()[:12]
    print(json.dumps({"s": s, "threads": torch.get_num_threads(), "losses": digest, "given": given, "omp": omp}))


def run_lever(args, lever: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in OMP_VARS}
    env.update(LEVERS[lever][0])
    cmd = [sys.executable, __file__, "--worker", lever, "--params", args.params, "--samples", args.samples,
           "--stores", args.stores, "--epochs", str(args.epochs)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"lever {lever} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def seeds_wall(params, variant: str, seeds, samples: str, stores: str, workers: int) -> tuple[float, dict]:
    """(wall seconds, {seed: test PCK@0.1}) of a variant's seeds through ablate.run_seeds."""
    import torch

    from affordtissue.io.cores import usable_cores
    from affordtissue.pipeline import ablate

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
    ap.add_argument("--levers", nargs="+", default=list(LEVERS), choices=list(LEVERS))
    ap.add_argument("--rounds", type=int, default=1, help="times each lever runs, alternating")
    ap.add_argument("--busy", type=int, default=1, help="spinning processes beside the busy runs")
    ap.add_argument("--variant", default="full", help="ablation variant whose seeds part 2 runs ('' to skip)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", help="also write the results here")
    ap.add_argument("--worker", choices=list(LEVERS), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return worker(args)
    import torch

    from affordtissue.config import load_params, section
    from affordtissue.io.cores import usable_cores

    params = load_params(args.params)
    cores = usable_cores()
    print(f"# threads benchmark: {platform.processor() or platform.machine()}, capability "
          f"{torch.backends.cpu.get_cpu_capability()}, usable cores {cores}, torch {torch.__version__}, "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load average {os.getloadavg()[0]:.2f} at start\n")
    runs = {lever: {"idle": [], "busy": []} for lever in args.levers}
    for r in range(args.rounds):
        for lever in (args.levers if r % 2 == 0 else args.levers[::-1]):
            runs[lever]["idle"].append(run_lever(args, lever))
            with Busy(args.busy):
                runs[lever]["busy"].append(run_lever(args, lever))
            print(f"round {r}, {lever}: idle {runs[lever]['idle'][-1]}, busy {runs[lever]['busy'][-1]}",
                  file=sys.stderr, flush=True)
    out = {"cpu": torch.backends.cpu.get_cpu_capability(), "usable_cores": cores, "levers": runs}
    ref = {c: runs[args.levers[0]][c][0]["losses"] for c in ("idle", "busy")}
    print(f"## decoder training, s/epoch (median of {args.epochs} epochs; the best of {args.rounds} "
          f"round(s)), beside {args.busy} busy core(s)\n")
    print(f"| lever | threads idle / busy | idle | busy | busy / idle | losses as {args.levers[0]}'s (idle, busy) |\n"
          "|---|---|---|---|---|---|")
    for lever, r in runs.items():
        idle, busy = (min(x["s"] for x in r[c]) for c in ("idle", "busy"))
        same = ", ".join("yes" if all(x["losses"] == ref[c] for x in r[c]) else "no" for c in ("idle", "busy"))
        print(f"| {lever} | {r['idle'][0]['threads']} / {r['busy'][0]['threads']} | {idle:.2f} | {busy:.2f} | "
              f"{busy / idle:.2f} | {same} |", flush=True)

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
