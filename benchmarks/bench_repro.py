"""`dvc repro`, stage by stage, in this checkout and another one (an earlier version), interleaved.

Each stage the two checkouts share runs forced (`dvc repro -f -s <stage>`) in one checkout, then
in the other, alternating which goes first, so a slow drift of the machine (another job, thermal
state, the page cache) falls on both sides alike. Prints seconds per stage for both, the ratio
(this / base) and the totals: of the shared stages, and of every stage, a stage one checkout
alone has timed there only (placed after the stage that precedes it there). Both checkouts need
their stages' inputs in the workspace (a `dvc repro` or `dvc checkout` done); the runs rewrite
each checkout's outputs and `dvc.lock` with what its own code computes.

    python benchmarks/bench_repro.py --base ../affordtissue-v0 [--stages decode train ...] [--out timings.json]

Measure on an idle machine: the figures are only as good as the machine is quiet.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def stages_of(repo: Path, dvc: str) -> list[str]:
    out = subprocess.run([dvc, "stage", "list", "--name-only"], cwd=repo, check=True, capture_output=True, text=True)
    return [s.strip() for s in out.stdout.splitlines() if s.strip()]


def merged_order(mine: list[str], theirs: list[str]) -> list[str]:
    """This checkout's stages in its order, each stage only the other has placed after the stage
    that precedes it there (or first)."""
    out = list(mine)
    for i, stage in enumerate(theirs):
        if stage not in out:
            before = next((s for s in reversed(theirs[:i]) if s in out), None)
            out.insert(out.index(before) + 1 if before else 0, stage)
    return out


def run_stage(repo: Path, dvc: str, stage: str, log) -> float:
    env = {**os.environ, "PYTHONPATH": str(repo / "src")}  # each checkout runs its own code
    t0 = time.perf_counter()
    proc = subprocess.run([dvc, "repro", "-f", "-s", stage], cwd=repo, env=env, stdout=log, stderr=subprocess.STDOUT)
    dt = time.perf_counter() - t0
    if proc.returncode:
        raise SystemExit(f"{repo}: dvc repro -f -s {stage} failed (exit {proc.returncode}); see {log.name}")
    return dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the other checkout (the version to compare against)")
    ap.add_argument("--this", default=str(Path(__file__).resolve().parents[1]), help="default: this checkout")
    ap.add_argument("--stages", nargs="*", default=None, help="default: every stage both checkouts have, in this one's order")
    ap.add_argument("--dvc", default=shutil.which("dvc") or "dvc")
    ap.add_argument("--out", default=None, help="JSON file for the timings")
    args = ap.parse_args(argv)
    import torch

    this, base = Path(args.this).resolve(), Path(args.base).resolve()
    mine, theirs = stages_of(this, args.dvc), stages_of(base, args.dvc)
    stages = args.stages or merged_order(mine, theirs)
    print(f"CPU capability {torch.backends.cpu.get_cpu_capability()}, {os.cpu_count()} cores, "
          f"load average at start {os.getloadavg()[0]:.2f}")
    only = {s: ("this" if s in mine else "base") for s in stages if (s in mine) != (s in theirs)}
    if only:
        print(f"stages in one checkout only (timed there, in its total): {sorted(only)}")
    rows = []
    log_path = Path(tempfile.gettempdir()) / "bench_repro.log"
    print(f"stage output: {log_path}")
    with open(log_path, "w") as log:
        for i, stage in enumerate(stages):
            order = [("base", base), ("this", this)] if i % 2 == 0 else [("this", this), ("base", base)]
            order = [(name, repo) for name, repo in order if only.get(stage, name) == name]
            t = {name: run_stage(repo, args.dvc, stage, log) for name, repo in order}
            rows.append({"stage": stage, "base_s": round(t["base"], 1) if "base" in t else None,
                         "this_s": round(t["this"], 1) if "this" in t else None, "first": order[0][0]})
            cell = {k: f"{t[k]:7.1f} s" if k in t else "      -  " for k in ("base", "this")}
            ratio = f"ratio {t['this'] / t['base']:.2f}  ({order[0][0]} first)" if len(t) == 2 else f"({only[stage]} only)"
            print(f"{stage:28s} base {cell['base']}  this {cell['this']}  {ratio}", flush=True)
    both = [r for r in rows if None not in (r["base_s"], r["this_s"])]
    sb, st = sum(r["base_s"] for r in both), sum(r["this_s"] for r in both)
    tb, tt = sum(r["base_s"] or 0 for r in rows), sum(r["this_s"] or 0 for r in rows)
    if len(both) < len(rows):
        print(f"{'shared stages':28s} base {sb:7.1f} s  this {st:7.1f} s  ratio {st / sb:.3f}")
    print(f"{'every stage':28s} base {tb:7.1f} s  this {tt:7.1f} s  ratio {tt / tb:.3f}")
    print(f"load average at end {os.getloadavg()[0]:.2f}")
    if args.out:
        Path(args.out).write_text(json.dumps({"cpu": torch.backends.cpu.get_cpu_capability(), "rows": rows,
                                              "base_total_s": round(tb, 1), "this_total_s": round(tt, 1),
                                              "shared_base_s": round(sb, 1), "shared_this_s": round(st, 1)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
