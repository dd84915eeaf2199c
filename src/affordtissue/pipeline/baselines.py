"""The `baselines` stage: the per-pair prior and the centre prior scored with the model's metrics
(`evaluation.baselines`): their summaries, and every frame's record (one CSV, a `baseline` column
naming the prior) for the report's event bootstrap."""

from __future__ import annotations

import argparse
import logging

from affordtissue.config import load_params
from affordtissue.data.regions import RegionRule
from affordtissue.data.samples import load_index
from affordtissue.evaluation.baselines import score_priors
from affordtissue.io.atomic import write_json
from affordtissue.io.tables import write_csv

log = logging.getLogger(__name__)

FRAME_COLUMNS = ("baseline", "sample_id", "event_id", "pair")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--samples", default="data/decoded/samples.h5")
    p.add_argument("--out", default="metrics/baselines.json")
    p.add_argument("--frames-out", default="metrics/baselines_frames.csv", help="per-frame records of both priors")


def run(args) -> int:
    params = load_params(args.params)
    targets = params.targets
    eval_cfg = params.eval
    index = load_index(args.samples, targets)
    rule = RegionRule.from_config(eval_cfg)
    result, frames = score_priors(index, targets.px, rule, eval_cfg.split)
    rows = [{"baseline": name, **r} for name, recs in frames.items() for r in recs]
    write_csv(args.frames_out, rows, list(FRAME_COLUMNS) + [k for k in rows[0] if k not in FRAME_COLUMNS])
    write_json(args.out, result)
    for name, s in result.items():
        o = s["overall"]
        log.info("%s: n=%d dice %.3f pck@0.05 %.3f pck@0.1 %.3f hd %.1f assd %.1f empty %.3f", name, o["n"],
                 o["dice"], o["pck@0.05"], o["pck@0.1"], o["hd"], o["assd"], o["empty"])
    return 0
