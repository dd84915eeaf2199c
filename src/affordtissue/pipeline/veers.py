"""`affordtissue veers` (the DVC stage `veers`): the monitor demo's veering clips, one per
tool-action pair of an unseen synthetic case (`monitor_demo.write_veers`), which the evaluate
stage streams through the safety monitor. With other data (`data.source` not synthetic) it writes an
empty list."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from affordtissue.config import load_params

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params", default="params.yaml", help="params file (reads sections synth and data)")
    parser.add_argument("--out", default="data/veers", help="folder for the clips and veers.json (replaced)")


def run(args: argparse.Namespace) -> int:
    from affordtissue.io.atomic import replacing, write_json
    from affordtissue.synth.monitor_demo import write_veers

    params = load_params(args.params)
    if params.data.source != "synthetic":
        with replacing(Path(args.out), folder=True) as work:
            write_json(work / "veers.json", {"veers": [], "note": "data.source is not synthetic: no synthetic veering clips"})
        log.info("data.source is not synthetic: no veering clips")
        return 0
    log.info("veering clips: %d in %s", len(write_veers(params.synth, args.out)), args.out)
    return 0
