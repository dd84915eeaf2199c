"""`affordtissue synthesize`: render the synthetic benchmark and its contact sheet."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from ..config import load_params, section

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params", default="params.yaml", help="params file (reads section synth)")
    parser.add_argument("--out", default="data/synthetic", help="dataset folder (replaced atomically)")
    parser.add_argument("--figures", default="reports/figures", help="folder for contact_sheet.png")


def run(args: argparse.Namespace) -> int:
    from .contact import contact_sheet, load_meta
    from .dataset import synthesize

    cfg = section(load_params(args.params), "synth")
    events = synthesize(cfg, args.out)
    sheet = contact_sheet(events, Path(args.figures) / "contact_sheet.png", load_meta(args.out))
    log.info("contact sheet: %s", sheet)
    return 0
