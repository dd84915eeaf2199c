"""Choose the safety monitor's margin without the test split: false stops on the nominal events of
one split (default val) and stops on veering clips of another unseen synthetic case, per margin.

    python benchmarks/monitor_margin.py [--params params.yaml] [--split val] [--case 1100]
        [--margins 0 0.02 0.04 0.06 0.08 0.10 0.12]

A margin is a fraction of the frame diagonal: a tip that near the predicted region counts as
inside it (MonitorConfig.margin_frac). The committed checkpoint's predictor runs once per refresh
frame (its heatmaps are cached across margins: only the monitor's rule differs). Reads the import
stage's manifest and data.root; never the test split, nor the veers the monitor stage scores
(case 1000). Prints one row per margin and the choice: the smallest margin whose false-stop rate
is at most --target with every veer stopped before contact, or where none is, the margin with
the fewest false stops among those that stop every veer (ties: the smaller margin).
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from affordtissue.config import device_of, load_params  # noqa: E402
from affordtissue.data.manifest import load_manifest, load_tips  # noqa: E402
from affordtissue.inference.monitor_score import load_veers, monitor_config, score_nominal, score_veer  # noqa: E402
from affordtissue.inference.predictor import AffordancePredictor  # noqa: E402
from affordtissue.synth.monitor_demo import write_veers  # noqa: E402


class CachedPredictor:
    """The predictor with predict_clips memoised on (tool, action, context bytes)."""

    def __init__(self, predictor):
        self._p, self._cache, self.calls = predictor, {}, 0

    def __getattr__(self, name):
        return getattr(self._p, name)

    def predict_clips(self, clips, tool, action):
        key = (tool, action, hashlib.sha1(clips.tobytes()).hexdigest())
        if key not in self._cache:
            self.calls += 1
            self._cache[key] = self._p.predict_clips(clips, tool, action)
        return self._cache[key]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--checkpoint", default="models/full/model.safetensors")
    ap.add_argument("--manifest", default="data/imported/manifest.csv")
    ap.add_argument("--split", default="val")
    ap.add_argument("--case", type=int, default=1100, help="synthetic case of the selection's veering clips")
    ap.add_argument("--margins", type=float, nargs="+", default=[0, 0.02, 0.04, 0.06, 0.08, 0.10, 0.12])
    ap.add_argument("--target", type=float, default=0.1, help="false-stop rate to reach")
    args = ap.parse_args()
    if args.split == "test":
        ap.error("the margin is chosen without the test split")
    params = load_params(args.params)
    predictor = CachedPredictor(AffordancePredictor.from_checkpoint(args.checkpoint, device_of(params)))
    events = [e for e in load_manifest(args.manifest, root=params.data.root, own_files=True) if e.split == args.split]
    events = [(e, t) for e in events if (t := load_tips(e)) is not None]
    missing = params.decode.missing_frames
    with tempfile.TemporaryDirectory() as tmp:
        write_veers(params.synth, Path(tmp) / "veers", case=args.case)
        veers = load_veers(Path(tmp) / "veers" / "veers.json")
        print(f"{len(events)} nominal {args.split} events with a tip track, {len(veers)} veering clips of case "
              f"{args.case}", flush=True)
        print("| margin (x diagonal) | false stops | rate | veers stopped before contact | frames to stop (mean) | s |")
        print("|---|---|---|---|---|---|")
        chosen, rows = None, []
        for m in args.margins:
            t0 = time.perf_counter()
            cfg = lambda fps: replace(monitor_config(fps), margin_frac=m)  # noqa: E731
            nominal = [score_nominal(predictor, e, t, config=cfg(e.fps), missing_frames=missing) for e, t in events]
            vs = [score_veer(predictor, v, config=cfg(v["fps"])) for v in veers]
            fs = sum(r["false_stop"] for r in nominal)
            stopped = sum(r["stopped_before_contact"] and not r["stopped_before_start"] for r in vs)
            fts = [r["frames_to_stop"] for r in vs if r["frames_to_stop"] is not None]
            rate = fs / max(1, len(nominal))
            print(f"| {m:.2f} | {fs}/{len(nominal)} | {rate:.3f} | {stopped}/{len(vs)} | "
                  f"{sum(fts) / max(1, len(fts)):.1f} | {time.perf_counter() - t0:.0f} |", flush=True)
            rows.append((m, rate, stopped == len(vs)))
            if chosen is None and rate <= args.target and stopped == len(vs):
                chosen = m
    if chosen is not None:
        print(f"chosen margin: {chosen} (the smallest with false-stop rate <= {args.target} and every veer stopped)")
        return 0
    safe = [(rate, m) for m, rate, all_stopped in rows if all_stopped]
    print(f"no margin reaches a false-stop rate <= {args.target} with every veer stopped; "
          + (f"chosen margin: {min(safe)[1]} (the fewest false stops, {min(safe)[0]:.3f}, with every veer stopped)"
             if safe else "no margin stops every veer"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
