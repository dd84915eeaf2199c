"""`affordtissue synthesize`: render the synthetic benchmark and its contact sheet."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from affordtissue.config import load_params, section

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params", default="params.yaml", help="params file (reads section synth)")
    parser.add_argument("--out", default="data/synthetic", help="dataset folder (replaced atomically)")
    parser.add_argument("--figures", default="reports/figures", help="folder for contact_sheet.png")


def run(args: argparse.Namespace) -> int:
    from affordtissue.data.manifest import load_manifest
    from affordtissue.synth.contact import contact_sheet, load_meta
    from affordtissue.synth.dataset import synthesize

    params = load_params(args.params)
    data = section(params, "data")
    if data.source == "manifest":
        # Own data: nothing to render; the contact sheet shows the user's manifest instead.
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "SKIPPED.txt").write_text("data.source is 'manifest': the synthetic benchmark was not rendered.\n")
        events = load_manifest(data.manifest, root=data.root)
        sheet = contact_sheet(events, Path(args.figures) / "contact_sheet.png",
                              missing_frames=section(params, "decode").missing_frames)
        log.info("data.source is manifest: no synthetic data rendered; contact sheet of %s: %s", data.manifest, sheet)
        return 0
    cfg = section(params, "synth")
    events = synthesize(cfg, args.out)
    sheet = contact_sheet(events, Path(args.figures) / "contact_sheet.png", load_meta(args.out))
    log.info("contact sheet: %s", sheet)
    return 0
