"""Where an ablation loses: test PCK@0.1 of the full model and of variants, by frame condition.

Needs the default pipeline's caches (`dvc repro` or `make run` first) and the synthetic
benchmark's `synth_meta.json`. Trains each named variant of params.yaml `ablations.variants` for
each seed with the `ablate` stage's own code (`ablate.run_variant`), scores the test split, and prints mean PCK@0.1 over
the seeds on the frames of each condition:

- smoke: the target frame inside a smoke-out (the view fully veiled) or clear;
- target moved over the context: how far the camera carried the target across the context frames;
- occluder: the clip's local occluder (tool, smoke, flap) or none;
- pair; and the number of instruments in the clip.

    python benchmarks/ablation_breakdown.py --variants full no_previous_frames --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from affordtissue.config import load_params  # noqa: E402
from affordtissue.pipeline.ablate import run_variant


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    ap.add_argument("--variants", nargs="+", default=["full", "no_previous_frames"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--samples", default=str(ROOT / "data/decoded/samples.h5"))
    ap.add_argument("--stores", default=str(ROOT / "data/embeddings"))
    ap.add_argument("--meta", default=str(ROOT / "data/synthetic/synth_meta.json"))
    ap.add_argument("--records", help="JSON file of per-frame results: runs found there are not retrained, "
                    "new runs are added (delete it after the caches change)")
    args = ap.parse_args()
    params = load_params(args.params)
    meta = json.loads(Path(args.meta).read_text())["events"]
    runs = {}
    saved = json.loads(Path(args.records).read_text()) if args.records and Path(args.records).exists() else {}
    for v in args.variants:
        for s in args.seeds:
            if f"{v}/{s}" in saved:
                runs[(v, s)] = saved[f"{v}/{s}"]
                continue
            summary, runs[(v, s)] = run_variant(params, v, s, args.samples, args.stores, with_records=True)
            print(f"{v} seed {s}: PCK@0.1 {summary['overall']['pck@0.1']:.3f}", flush=True)
    if args.records:
        saved.update({f"{v}/{s}": r for (v, s), r in runs.items()})
        Path(args.records).write_text(json.dumps(saved, default=float))
    for v in args.variants:
        per_seed = [np.mean([r["pck@0.1"] for r in runs[(v, s)]]) for s in args.seeds]
        print(f"{v}: PCK@0.1 {np.mean(per_seed):.3f} ± {np.std(per_seed, ddof=1) if len(per_seed) > 1 else 0:.3f}")

    def smoke(r):
        a = meta[r["event_id"]].get("smokeout_frames") or []
        return "smoke-out (veiled t0)" if a and a[0] <= r["t0"] <= a[1] else "clear t0"

    reach = (int(params["clip"]["frames"]) - 1) * int(params["clip"]["stride"])   # frames back to the oldest context frame
    tracks = {}

    def motion(r):
        if r["event_id"] not in tracks:
            tracks[r["event_id"]] = np.load(Path(args.meta).parent / "tracks" / f"{r['event_id']}.npy").mean(axis=1)
        c = tracks[r["event_id"]]
        t0 = int(r["t0"])
        d = float(np.linalg.norm(c[t0] - c[max(t0 - reach, 0)]))
        return "<20 px" if d < 20 else "20-60 px" if d < 60 else ">60 px"

    conditions = {
        "smoke": smoke,
        "target moved over the context": motion,
        "occluder": lambda r: meta[r["event_id"]]["occluder"] or "none",
        "pair": lambda r: r["pair"],
        "instruments": lambda r: f"{len(meta[r['event_id']]['tools'])} in the clip",
    }
    first = runs[(args.variants[0], args.seeds[0])]
    for name, key in conditions.items():
        groups = sorted({key(r) for r in first})
        print(f"\n| {name} | frames | " + " | ".join(args.variants) + " |")
        print("|---|---|" + "---|" * len(args.variants))
        for g in groups:
            n = sum(key(r) == g for r in first)
            cells = []
            for v in args.variants:
                per_seed = [np.mean([r["pck@0.1"] for r in runs[(v, s)] if key(r) == g]) for s in args.seeds]
                sd = f" ± {np.std(per_seed, ddof=1):.3f}" if len(per_seed) > 1 else ""
                cells.append(f"{np.mean(per_seed):.3f}{sd}")
            print(f"| {g} | {n} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
