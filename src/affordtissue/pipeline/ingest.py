"""The `import` stage: the source params name -> the manifest decode reads.

`data.source` picks the reader, `data.input` is the source's own file, `data.root` the folder of
its videos and frames (every path of the source resolves under it):

| data.source | data.input | reader |
|---|---|---|
| synthetic | the benchmark's index CSV (data/synthetic/index.csv) | the AffordTissue contract (`importers.contract`), as the synthesize stage wrote it |
| affordtissue | the contract's index CSV | `importers.contract.import_contract` with params importer.affordtissue |
| cholect50 | a label JSON or a folder of them | `importers.cholect50.read_cholect50` with params importer.cholect50 |
| manifest | a ready manifest (CSV or JSONL) | `manifest.load_manifest`, its tracks and tips under data.root |

Every source maps its tool and action names through importer.tools / importer.actions. Where the
source gives no split, the split params assign one by case here, so the manifest carries its
split. The output folder (`importers.write_import`: manifest.csv, tracks.npz, tips.npz,
summary.json) replaces the previous one only once it is valid; the contact sheet (one event per
pair, `evaluation.contact`) is drawn from it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from pathlib import Path

from affordtissue.config import Params, load_params
from affordtissue.data.importers import Imported, write_import
from affordtissue.data.manifest import assign_splits, load_manifest, training_only

log = logging.getLogger(__name__)

# The params sections and keys the stage reads (dvc.yaml lists them).
READS = ("data", "importer", "split", "decode.missing_frames")


def read_source(params: Params) -> Imported:
    """What `data.source` reads from `data.input` under `data.root` (module docstring)."""
    from affordtissue.data.importers.cholect50 import read_cholect50
    from affordtissue.data.importers.contract import import_contract

    data, imp = params.data, params.importer
    if data.source in ("synthetic", "affordtissue"):
        return import_contract(data.input, data.root, imp.affordtissue, imp.tool_names(), imp.action_names(),
                               concurrent=imp.concurrent)
    if data.source == "cholect50":
        cfg = imp.cholect50
        return read_cholect50(data.input, data.root, anticipation_s=cfg.anticipation_s, quiet_s=cfg.quiet_s,
                              missing_frames=params.decode.missing_frames, splits=dict(cfg.splits),
                              on_bad_label_file=cfg.on_bad_label_file, tools=imp.tool_names(),
                              actions=imp.action_names(), concurrent=imp.concurrent)
    # A ready manifest: validated as decode would, splits left as it has them (none: assigned below).
    events = load_manifest(data.input, root=data.root, keep_splits=True)
    return Imported(events, summary={"source": "manifest", "manifest": str(data.input), "events": len(events)})


def with_splits(imported: Imported, params: Params) -> Imported:
    """`imported` with every event's split: the source's, or by case from the split params; the
    concurrent events of val and test cases dropped (counted as `concurrent_dropped`)."""
    summary = dict(imported.summary)
    events = imported.events
    if not any(e.split for e in events):
        split = params.split
        by_case = assign_splits([e.case_id for e in events], split.seed, dict(split.fractions))
        events = [dataclasses.replace(e, split=by_case[e.case_id]) for e in events]
        summary["splits_from"] = "split params"
    kept = training_only(events)
    if any(e.kind == "concurrent" for e in events):
        summary["concurrent_events"] = sum(e.kind == "concurrent" for e in kept)
        summary["concurrent_dropped"] = len(events) - len(kept)
    return dataclasses.replace(imported, events=kept, summary=summary)


def import_source(params: Params, out_dir) -> tuple[list, dict]:
    """Read the source and write the import folder `out_dir`; returns (events, summary)."""
    imported = with_splits(read_source(params), params)
    counts = {s: sum(e.split == s for e in imported.events) for s in ("train", "val", "test")}
    summary = {**imported.summary, "events_per_split": counts,
               "cases_per_split": {s: len({e.case_id for e in imported.events if e.split == s}) for s in counts}}
    events = write_import(out_dir, dataclasses.replace(imported, summary=summary), params.data.root)
    return events, summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params", default="params.yaml", help="params file (reads %s)" % ", ".join(READS))
    parser.add_argument("--out", default="data/imported", help="import folder: manifest.csv, tracks.npz, tips.npz, "
                                                               "summary.json (replaced atomically)")
    parser.add_argument("--figures", default="reports/figures", help="folder for contact_sheet.png ('' for none)")


def run(args: argparse.Namespace) -> int:
    from affordtissue.evaluation.contact import contact_sheet, load_meta

    params = load_params(args.params)
    events, summary = import_source(params, args.out)
    log.info("import (%s from %s): %d events, %s", params.data.source, params.data.input, len(events),
             json.dumps({k: summary[k] for k in ("events_per_split", "skipped") if k in summary}))
    if args.figures:
        sheet = contact_sheet(events, Path(args.figures) / "contact_sheet.png", load_meta(params.data.root),
                              missing_frames=params.decode.missing_frames)
        log.info("contact sheet: %s", sheet)
    return 0
