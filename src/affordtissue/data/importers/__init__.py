"""Importers: a data source -> an AffordTissue manifest (manifest.py schema).

Each source has a reader that returns an `Imported` (events, per-frame tracks and tips, a
summary): the AffordTissue annotation contract (`contract.import_contract`, which the synthetic
benchmark writes too), CholecT50 label files (`cholect50.read_cholect50`), or a ready manifest.
`write_import` writes any of them as the import stage's output folder:

| path | content |
|---|---|
| manifest.csv | the events (manifest.py), paths relative to the folder |
| tracks.npz | per event id (those with a track): float32 (n_frames, 4, 2) keypoints, NaN rows where unannotated |
| tips.npz | per event id (those with tips): float32 (n_frames, 2) acting tool tip, NaN where unknown |
| summary.json | what was read, kept and skipped |

The folder is built beside its final path and renamed into place only after the written manifest
passed the pipeline's validator, so a failed import leaves the previous one whole.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from affordtissue.data.importers.contract import Imported
from affordtissue.data.manifest import load_manifest, write_manifest
from affordtissue.io.atomic import replacing, save_npz

__all__ = ["Imported", "write_import"]


def write_import(out_dir, imported: Imported, root) -> list:
    """Write `imported` as the folder `out_dir` (module docstring), atomically; returns the events
    as the written manifest gives them back (validated, paths resolved, splits as written)."""
    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    with replacing(out, folder=True) as tmp:
        events = []
        for e in imported.events:
            track = str(tmp / "tracks.npz") if e.event_id in imported.tracks else e.track
            tips = str(tmp / "tips.npz") if e.event_id in imported.tips else e.tips
            events.append(dataclasses.replace(e, track=track, tips=tips))
        if imported.tracks:
            save_npz(tmp / "tracks.npz", imported.tracks)
        if imported.tips:
            save_npz(tmp / "tips.npz", imported.tips)
        write_manifest(events, tmp / "manifest.csv")
        (tmp / "summary.json").write_text(json.dumps(imported.summary, indent=1, sort_keys=True) + "\n")
        load_manifest(tmp / "manifest.csv", root=root, own_files=True)  # the pipeline's validator, before the rename
    return load_manifest(out / "manifest.csv", root=root, own_files=True, keep_splits=True)
