"""Contact sheet: one event per tool-action pair, frames at several times before onset, the
annotated region drawn (the import stage writes it for every source)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from affordtissue.constants import PAIRS
from affordtissue.data.manifest import load_track
from affordtissue.io.atomic import replacing

BEFORE_S = (3.0, 2.0, 1.0, 0.2)   # seconds before onset shown per row (clamped to first_frame)


def read_frames(video: str, indices, missing_frames: str = "error") -> dict[int, np.ndarray]:
    """RGB frames of a video file or frames folder at the given indices (one sequential pass);
    `missing_frames` as decode.missing_frames for gaps in a frame folder."""
    from affordtissue.io.video import FrameSource

    with FrameSource.open(video, missing_frames=missing_frames) as src:
        return src.read(sorted(set(int(i) for i in indices)))


def pick_events(events, meta: dict | None = None) -> list:
    """One event per pair; alternate rows prefer an occluded event and a several-tool scene."""
    meta = meta or {}
    chosen = []
    for p, (action, tool) in enumerate(PAIRS):
        cands = [e for e in events if (e.action, e.tool) == (action, tool)]
        if not cands:
            continue

        def score(e):
            m = meta.get(e.event_id, {})
            occl = bool(m.get("occluder"))
            return (occl == (p % 2 == 1), len(m.get("tools", [])) >= 2)

        chosen.append(max(cands, key=score))
    return chosen


def contact_sheet(events, path, meta: dict | None = None, before_s=BEFORE_S, missing_frames: str = "error") -> Path:
    """Write a PNG grid: rows = pairs, columns = times before onset, target polygon drawn.
    Videos of other sizes than the first row's are scaled to its width."""
    meta = meta or {}
    rows = []
    for e in pick_events([e for e in events if e.kind == "onset"], meta):  # pre-onset frames only
        idx = [min(max(e.first_frame, e.onset_frame - int(round(s * e.fps))), e.last_frame) for s in before_s]
        frames = read_frames(e.video, idx, missing_frames)
        track = load_track(e)
        cells = []
        for s, i in zip(before_s, idx):
            img = frames[i].copy()
            poly = track[i] if track is not None else np.asarray(e.keypoints)
            if np.isfinite(poly).all():  # a track frame without an annotation draws none
                cv2.polylines(img, [np.round(poly * 16).astype(np.int32)], True, (60, 255, 60), 1, cv2.LINE_AA, shift=4)
                c = poly.mean(axis=0)
                cv2.circle(img, (int(c[0]), int(c[1])), 2, (60, 255, 60), -1, cv2.LINE_AA)
            big = cv2.resize(img, (img.shape[1] * 2, img.shape[0] * 2), interpolation=cv2.INTER_LINEAR)
            fs = float(np.clip(big.shape[1] / 1400.0, 0.28, 0.5))
            _label(big, f"onset - {s:g} s (frame {i})", (6, int(10 + 30 * fs)), fs)
            cells.append(big)
        m = meta.get(e.event_id, {})
        tools = ", ".join(f"{t['kind']}:{t['role']}" for t in m.get("tools", []))
        head = f"{e.action}-{e.tool} | {e.event_id} ({e.split}) | target: {m.get('site', '?')}"
        head += f" | occluder: {m.get('occluder') or 'none'} | tools: {tools}"
        width = sum(c.shape[1] for c in cells) + 6 * (len(cells) - 1)
        fs = 0.6
        while fs > 0.3 and cv2.getTextSize(head, cv2.FONT_HERSHEY_SIMPLEX, fs, 1)[0][0] > width - 16:
            fs -= 0.05
        strip = np.full((30, width, 3), 24, np.uint8)
        _label(strip, head, (8, 21), fs)
        gap = np.full((cells[0].shape[0], 6, 3), 24, np.uint8)
        row = [cells[0]]
        for c in cells[1:]:
            row += [gap, c]
        row = np.concatenate(row, axis=1)
        if rows and row.shape[1] != rows[0].shape[1]:  # another video size (real data)
            w0 = rows[0].shape[1]
            row = cv2.resize(row, (w0, max(1, round(row.shape[0] * w0 / row.shape[1]))), interpolation=cv2.INTER_AREA)
            strip = cv2.resize(strip, (w0, strip.shape[0]), interpolation=cv2.INTER_AREA)
        rows += [strip, row]
    if not rows:
        raise ValueError("contact sheet: no events")
    sheet = np.concatenate(rows, axis=0)
    path = Path(path)
    with replacing(path) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
            raise RuntimeError(f"could not write {tmp}")
    return path


def _label(img, text, org, size=0.5):
    """White text on a dark box (an outline would change the glyph advance in OpenCV)."""
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, size, 1)
    x, y = org
    cv2.rectangle(img, (x - 3, y - h - 4), (x + w + 3, y + base + 2), (20, 20, 20), -1)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, size, (255, 255, 255), 1, cv2.LINE_AA)


def load_meta(root) -> dict:
    """Per event id, the synthetic benchmark's record (synth_meta.json in `root`), or {}."""
    p = Path(root) / "synth_meta.json"
    return json.loads(p.read_text())["events"] if p.exists() else {}


__all__ = ["contact_sheet", "pick_events", "read_frames", "load_meta"]
