"""The `monitor` stage: the safety monitor scored (`inference.monitor_score`), with the checkpoint's
predictor run live on the videos.

Streamed through every test event evaluate scored (its per-frame CSV) that has a tip track (the
manifest's `tips`): false stops before onset and the share of `unknown` frames; with `--veers`,
also the monitor demo's veering clips (the `veers` stage), frames from the veer-off to the
stop. The headline figures go to the `--out` metrics file, the per-event records to
`--events-out` (not a DVC metric).
"""

from __future__ import annotations

import argparse
import csv
import logging

from affordtissue.config import (
    check_unchanged,
    device_of,
    expected_training,
    load_params,
)
from affordtissue.data.manifest import load_manifest, load_tips
from affordtissue.inference.monitor_score import (
    MonitorScore,
    load_veers,
    score_nominal,
    score_veer,
)
from affordtissue.inference.predictor import AffordancePredictor
from affordtissue.io.atomic import write_json
from affordtissue.model.checkpoint import expectations

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--manifest", default="data/imported/manifest.csv", help="the import stage's manifest: videos and tips")
    p.add_argument("--checkpoint", default="models/full/model.safetensors")
    p.add_argument("--frames", default="metrics/full_frames.csv", help="evaluate's per-frame results: the scored test events")
    p.add_argument("--veers", default=None, help="veers.json of the monitor demo's veering clips (the veers stage)")
    p.add_argument("--out", default="metrics/monitor.json", help="the monitor's headline figures (JSON)")
    p.add_argument("--events-out", default="metrics/monitor_events.json", help="the monitor's per-event records (JSON)")


def scored_events(frames_csv) -> list[str]:
    """The event ids of evaluate's per-frame CSV, in its order."""
    with open(frames_csv, newline="") as f:
        return list(dict.fromkeys(row["event_id"] for row in csv.DictReader(f)))


def score_monitor(predictor, events: dict, event_ids, veers_path, missing_frames: str) -> MonitorScore:
    """The safety monitor on the scored test events with a tip track, and on the veering clips."""
    nominal = []
    for eid in event_ids:
        tips = load_tips(events[eid]) if eid in events else None
        if tips is not None:
            nominal.append(score_nominal(predictor, events[eid], tips, missing_frames=missing_frames))
    veers = [score_veer(predictor, v) for v in load_veers(veers_path)] if veers_path else []
    return MonitorScore(nominal, veers)


def run(args) -> int:
    params = load_params(args.params)
    predictor = AffordancePredictor.from_checkpoint(args.checkpoint, device_of(params),
                                                    expect=expectations(**expected_training(params)))
    events = {e.event_id: e for e in load_manifest(args.manifest, root=params.data.root, own_files=True)}
    monitor = score_monitor(predictor, events, scored_events(args.frames), args.veers,
                            params.decode.missing_frames)
    check_unchanged(params, "the monitor's metrics")
    write_json(args.events_out, monitor.records())
    write_json(args.out, monitor.summary())
    log.info("safety monitor: %s", monitor.summary())
    return 0
