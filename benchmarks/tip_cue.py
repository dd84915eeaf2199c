"""How far the acting tool's own tip, last seen before t0, is from where it acts (CholecT50).

An analysis, not a model: for every frame a leave-one-video-out run scored (`affordtissue lovo`,
its `<work>/<video>/fold.json` records), find the label rows of the event's instrument in the
latest labelled frame at or before t0 (at most `--window` seconds back, never before the event's
first usable frame's window), take the centre of its tip box (the nearest one when the
instrument appears twice is NOT chosen: the first row is, as a tracker without the answer
would), and score it like a keypoint prediction: PCK@0.05 and PCK@0.1 of the distance to the
target box's centre, over the frame's longer side (the pipeline's PCK normalisation). Frames
where the tool is not seen count as misses; the model's and the priors' PCK@0.1 on the same
frames are printed beside it, pooled over the folds.

    python benchmarks/tip_cue.py --labels <cholect50>/labels --work data/lovo [--window 5]
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from affordtissue.data.importers.cholect50 import INSTRUMENTS

INSTRUMENT_ID = {name: i for i, name in INSTRUMENTS.items()}  # CholecT50's ids of the tool names


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--labels", required=True)
    ap.add_argument("--work", required=True, help="the lovo --work folder (manifest.csv, <video>/fold.json)")
    ap.add_argument("--window", type=int, default=5, help="seconds (1 fps frames) to look back from t0")
    args = ap.parse_args(argv)
    work = Path(args.work)
    events = {r["event_id"]: r for r in csv.DictReader(open(work / "manifest.csv"))}
    labels = {}
    dist, seen, prior_hits = [], [], defaultdict(list)
    for fold in sorted(p.parent for p in work.glob("*/fold.json")):
        recs = json.load(open(fold / "fold.json"))["records"]
        model = recs["model"]
        seeds = sorted(model)
        for k, rec in enumerate(model[seeds[0]]):
            ev = events[rec["event_id"]]
            vid = ev["case_id"]
            if vid not in labels:
                labels[vid] = json.load(open(Path(args.labels) / f"{vid}.json"))["annotations"]
            ann, t0 = labels[vid], int(rec["t0"])
            w, h = float(ev["width"]), float(ev["height"])
            target = np.array(json.loads(ev["keypoints"]), float).mean(0)
            tip = None
            for u in range(t0, t0 - args.window - 1, -1):
                rows = [r for r in ann.get(str(u), []) if r[1] == INSTRUMENT_ID[ev["tool"]] and r[3] >= 0]
                if rows:
                    r = rows[0]
                    tip = np.array([(r[3] + r[5] / 2) * w, (r[4] + r[6] / 2) * h])
                    break
            seen.append(tip is not None)
            dist.append(np.inf if tip is None else float(np.linalg.norm(tip - target) / max(w, h)))
            prior_hits["model"].append(np.mean([model[s][k]["pck@0.1"] for s in seeds]))
            for name in ("pair_prior", "centre_prior"):
                prior_hits[name].append(recs[name][k]["pck@0.1"])
    d = np.array(dist)
    print(f"{len(d)} scored frames; the acting tool's tip seen within {args.window} s before t0: "
          f"{np.mean(seen):.3f} of them")
    print(f"last-seen tip      PCK@0.05 {np.mean(d <= 0.05):.3f}  PCK@0.1 {np.mean(d <= 0.1):.3f}")
    for name, hits in prior_hits.items():
        print(f"{name:18s} PCK@0.1 {np.mean(hits):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
