"""`affordtissue synthesize`: render the synthetic benchmark as the AffordTissue contract."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from affordtissue.config import load_params

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params", default="params.yaml", help="params file (reads sections synth, data.source)")
    parser.add_argument("--out", default="data/synthetic", help="dataset folder (replaced atomically)")


def run(args: argparse.Namespace) -> int:
    from affordtissue.synth.dataset import synthesize

    params = load_params(args.params)
    if params.data.source != "synthetic":
        # Other data: nothing to render (the import stage reads data.input instead).
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "SKIPPED.txt").write_text(f"data.source is {params.data.source!r}: the synthetic benchmark was not "
                                         f"rendered.\n")
        log.info("data.source is %s: no synthetic data rendered", params.data.source)
        return 0
    index = synthesize(params.synth, args.out)
    log.info("synthetic benchmark: %s", index)
    return 0
