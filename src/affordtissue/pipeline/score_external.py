"""`affordtissue score-external`: an external model's polygons, masks or points scored by the paper's
protocol (`evaluation.external`)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from affordtissue.config import load_params
from affordtissue.data.regions import RegionRule
from affordtissue.data.samples import load_index
from affordtissue.evaluation.external import score_external
from affordtissue.io.atomic import write_json

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--predictions", required=True,
                   help="JSONL or CSV, one row per sample_id with exactly one of polygon, mask (PNG path), point")
    p.add_argument("--samples", default="data/decoded/samples.h5")
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--name", default=None, help="model name (default: the predictions file's stem)")
    p.add_argument("--out", default=None, help="default: metrics/external/<name>.json (the report stage reads that folder)")
    p.add_argument("--point-sigma", type=float, default=None,
                   help="sigma (px) of the Gaussian at a predicted point (default: targets.sigma_min_px)")


def run(args) -> int:
    params = load_params(args.params)
    targets = params.targets
    eval_cfg = params.eval
    name = args.name or Path(args.predictions).stem
    out = args.out or f"metrics/external/{name}.json"
    index = load_index(args.samples, targets)
    rule = RegionRule.from_config(eval_cfg)
    summary = score_external(args.predictions, index, targets, rule, split=eval_cfg.split,
                             point_sigma=args.point_sigma)
    write_json(out, {name: summary})
    o = summary["overall"]
    log.info("%s: n=%d dice %.3f pck@0.05 %.3f pck@0.1 %.3f hd %.1f assd %.1f empty %.3f -> %s", name, o["n"],
             o["dice"], o["pck@0.05"], o["pck@0.1"], o["hd"], o["assd"], o["empty"], out)
    return 0
