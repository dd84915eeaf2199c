"""The AffordTissue annotation contract -> manifest events (docs/pipeline.md, "The AffordTissue
contract").

The paper's benchmark clips come as:
- an **index CSV**, one row per clip: `case_dir, clip_stem, json_path, mp4_path, frames_dir,
  start_frame, end_frame, video_num_frames, video_fps, video_duration_ms, clip_num_frames,
  split_name` (an optional `source` column names the dataset; else it is `case_dir` less a
  trailing `_<number>`: `cholec80_20` -> `cholec80`);
- a **clip**: an mp4 (`mp4_path`; its frame k is source frame `start_frame + k`) or a folder of
  `frame_00001.png`, ... (`frames_dir`; source frame i is `frame_{i - start_frame + 1:05d}.png`);
- a **JSON per clip**: `tool`, `action`, `affordance_range {start, end}`, `action_range
  {start, ...}` (source-video frame indices) and `points`, a list of `{frameIndex, type, x, y}`
  with `type` one of contact, tool_tip, tool_anchor, in pixels of the frame.

How a clip becomes an event (frame numbers of the clip, 0 = `start_frame`):
- target frames: `[affordance.start, min(affordance.end, action.start - 1)]` (the manifest's
  `first_frame` and `last_frame`), the onset `action.start`, and only frames holding contact
  points: the per-frame polygon of up to four contact points, ordered by angle around their mean,
  is the event's track (all NaN on frames without contacts). Fewer than four points are padded
  to four vertices that keep the polygon and its area centroid (3: the longest edge's midpoint
  added; 2 or 1: points repeated, a degenerate polygon whose centroid is their mean).
- `tool_tip` points (their mean where a frame has two) are the event's tip track (NaN elsewhere);
  `tool_anchor` points are not used.
- the tool and action strings map to the six pairs through params' vocabulary (case and spacing
  insensitive); the split is `split_name`, one per `case_dir`.

Paths in the index are the authors' (absolute paths of their machine): each is re-rooted under
the data root (`reroot`: `auto` strips the longest folder prefix the index's absolute paths
share; or a given prefix), relative paths are taken from the data root, and a path that escapes
the root is an error naming the row. Every bad field is one `ContractError` line naming the file,
the clip and the field.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from affordtissue.config import ContractImportConfig, normal_name
from affordtissue.constants import PAIR_NAMES, PAIRS, SPLITS
from affordtissue.data.manifest import Event
from affordtissue.io.video import IMAGE_EXTS, FrameSource, VideoReadError

INDEX_COLUMNS = ("case_dir", "clip_stem", "json_path", "mp4_path", "frames_dir", "start_frame", "end_frame",
                 "video_num_frames", "video_fps", "video_duration_ms", "clip_num_frames", "split_name")
POINT_TYPES = ("contact", "tool_tip", "tool_anchor")
MAX_CONTACTS = 4
FRAME_FILE = re.compile(r"frame_(\d{5})\.png")


class ContractError(ValueError):
    """A bad index row or clip JSON; the message names the file, the clip and the field."""


@dataclass
class Imported:
    """What an importer read: the events, their per-frame tracks and tips (event id -> float32
    array), and a summary of what was kept and skipped."""

    events: list
    tracks: dict = field(default_factory=dict)   # (n_frames, 4, 2), NaN rows where unannotated
    tips: dict = field(default_factory=dict)     # (n_frames, 2), NaN rows where unknown
    summary: dict = field(default_factory=dict)


def _source_of(case_dir: str) -> str:
    return re.sub(r"_\d+$", "", case_dir) or case_dir


def _int(raw, where: str) -> int:
    try:
        v = float(raw)
    except (TypeError, ValueError):
        raise ContractError(f"{where}: not a number: {raw!r}") from None
    if not math.isfinite(v) or v != int(v):
        raise ContractError(f"{where}: not a whole number: {raw!r}")
    return int(v)


def _float(raw, where: str) -> float:
    try:
        v = float(raw)
    except (TypeError, ValueError):
        raise ContractError(f"{where}: not a number: {raw!r}") from None
    if not math.isfinite(v):
        raise ContractError(f"{where}: not a finite number: {raw!r}")
    return v


def read_index(path: Path) -> list[tuple[int, dict]]:
    """(row number, row) of the index CSV, the header counted as row 1; every column present."""
    if not path.is_file():
        raise ContractError(f"{path}: index CSV not found")
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            header = reader.fieldnames or []
            rows = [(i, dict(r)) for i, r in enumerate(reader, start=2)]
    except UnicodeDecodeError as e:
        raise ContractError(f"{path}: not UTF-8 text (offset {e.start}); save the index as UTF-8") from None
    missing = [c for c in INDEX_COLUMNS if c not in header]
    if missing:
        raise ContractError(f"{path}: column {missing[0]!r} missing; the index has {header}")
    if not rows:
        raise ContractError(f"{path}: the index has no rows")
    return rows


def reroot_prefix(rows, reroot: str) -> str:
    """The prefix of the index's absolute paths that the data root replaces: `auto` -> the longest
    folder prefix they share ('' when none is absolute), else `reroot` itself."""
    if reroot != "auto":
        return reroot
    absolute = [r[c] for _, r in rows for c in ("json_path", "mp4_path", "frames_dir")
                if (r.get(c) or "").startswith("/")]
    if not absolute:
        return ""
    if len(absolute) == 1:
        return os.path.dirname(absolute[0])
    return os.path.commonpath(absolute)


class _Resolver:
    """Index paths -> paths under the data root (resolved; must stay inside it)."""

    def __init__(self, index: Path, root: Path, prefix: str):
        self.index, self.root, self.prefix = index, Path(root), prefix.rstrip("/")
        self.real_root = self.root.resolve()

    def __call__(self, given: str, row: int, clip: str, name: str) -> Path:
        if given.startswith("/"):
            if not self.prefix or not (given == self.prefix or given.startswith(self.prefix + "/")):
                raise ContractError(f"{self.index}: row {row} (clip {clip}) field {name}: {given} does not start "
                                    f"with the re-root prefix {self.prefix!r} (importer.affordtissue.reroot)")
            rel = given[len(self.prefix):].lstrip("/")
        else:
            rel = given
        path = (self.root / rel).resolve()
        if not path.is_relative_to(self.real_root):
            raise ContractError(f"{self.index}: row {row} (clip {clip}) field {name}: {given} resolves to {path}, "
                                f"outside data.root {self.root}")
        if not path.exists():
            raise ContractError(f"{self.index}: row {row} (clip {clip}) field {name}: {given} -> {path}: not found")
        return path


def _check_frames_dir(folder: Path, n: int, where: str) -> None:
    """frame_00001.png .. frame_{n:05d}.png and nothing else that names a frame."""
    if not folder.is_dir():
        raise ContractError(f"{where}: {folder} is not a folder")
    names = os.listdir(folder)
    stray = sorted(f for f in names if f.lower().endswith(IMAGE_EXTS) and not FRAME_FILE.fullmatch(f))
    if stray:
        raise ContractError(f"{where}: {folder}: {stray[0]} is not named frame_NNNNN.png (the folder's images are "
                            f"the clip's frames in name order)")
    numbers = sorted(int(m.group(1)) for m in map(FRAME_FILE.fullmatch, names) if m)
    missing = sorted(set(range(1, n + 1)) - set(numbers))
    if missing:
        raise ContractError(f"{where}: {folder}: frame_{missing[0]:05d}.png missing ({len(missing)} of "
                            f"clip_num_frames {n} missing)")
    extra = [k for k in numbers if k > n]
    if extra:
        raise ContractError(f"{where}: {folder}: frame_{extra[0]:05d}.png lies past clip_num_frames {n}")


def ordered_polygon(points: np.ndarray) -> np.ndarray:
    """(4, 2) polygon of 1-4 points ordered by angle around their mean, padded to 4 vertices with
    the same polygon and area centroid (module docstring)."""
    p = np.asarray(points, np.float64)
    c = p.mean(axis=0)
    p = p[np.argsort(np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0]), kind="stable")]
    if len(p) == 4:
        return p
    if len(p) == 3:
        edges = np.linalg.norm(p - np.roll(p, -1, axis=0), axis=1)
        k = int(np.argmax(edges))
        return np.insert(p, k + 1, (p[k] + p[(k + 1) % 3]) / 2, axis=0)
    if len(p) == 2:
        return np.stack([p[0], p[1], p[1], p[0]])
    return np.repeat(p, 4, axis=0)


def _json(path: Path, where: str) -> dict:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ContractError(f"{where}: not readable JSON ({e})") from None
    if not isinstance(doc, dict):
        raise ContractError(f"{where}: expected a JSON object, got {type(doc).__name__}")
    return doc


def _range(doc: dict, name: str, keys: tuple, where: str) -> dict:
    got = doc.get(name)
    if not isinstance(got, dict):
        raise ContractError(f"{where}: field {name!r} missing (expected {{{', '.join(keys)}}})")
    out = {}
    for k in keys:
        if got.get(k) is None:
            raise ContractError(f"{where}: field {name}.{k} missing")
        out[k] = _int(got[k], f"{where}: field {name}.{k}")
    return out


def _ranges(doc: dict, jat: str, start: int, end: int) -> tuple[dict, dict]:
    """The clip's affordance_range {start, end} and action_range {start}, checked against each
    other and the clip's frames [start, end]."""
    aff = _range(doc, "affordance_range", ("start", "end"), jat)
    act = _range(doc, "action_range", ("start",), jat)
    if aff["end"] < aff["start"]:
        raise ContractError(f"{jat}: field affordance_range.end: {aff['end']} is before its start {aff['start']}")
    if act["start"] < aff["start"]:
        raise ContractError(f"{jat}: field action_range.start: {act['start']} is before affordance_range.start "
                            f"{aff['start']}")
    if act["start"] == aff["start"]:
        raise ContractError(f"{jat}: field action_range.start: {act['start']} leaves no frame before the action "
                            f"(affordance_range.start is {aff['start']})")
    for name, v in (("affordance_range.start", aff["start"]), ("affordance_range.end", aff["end"]),
                    ("action_range.start", act["start"])):
        if not start <= v <= end:
            raise ContractError(f"{jat}: field {name}: frame {v} is outside the clip [{start}, {end}]")
    return aff, act


def _points(doc: dict, jat: str, start: int, end: int, width: int, height: int) -> tuple[dict, dict]:
    """({clip frame: [(x, y), ...]} of the contact points, the same of the tool tips), every point
    checked: its keys, type, frame inside the clip, position inside the frame; at most four
    contact points a frame."""
    points = doc.get("points")
    if not isinstance(points, list):
        raise ContractError(f"{jat}: field 'points' missing (expected a list of {{frameIndex, type, x, y}})")
    contacts, tipped = {}, {}
    for k, pt in enumerate(points):
        pat = f"{jat}: field points[{k}]"
        if not isinstance(pt, dict):
            raise ContractError(f"{pat}: expected {{frameIndex, type, x, y}}, got {pt!r}")
        for key in ("frameIndex", "type", "x", "y"):
            if pt.get(key) is None:
                raise ContractError(f"{pat}.{key}: missing")
        if pt["type"] not in POINT_TYPES:
            raise ContractError(f"{pat}.type: {pt['type']!r} is none of {list(POINT_TYPES)}")
        f = _int(pt["frameIndex"], f"{pat}.frameIndex")
        if not start <= f <= end:
            raise ContractError(f"{pat}.frameIndex: frame {f} is outside the clip [{start}, {end}]")
        x, y = _float(pt["x"], f"{pat}.x"), _float(pt["y"], f"{pat}.y")
        if not (0 <= x <= width and 0 <= y <= height):
            raise ContractError(f"{pat}: point ({x:g}, {y:g}) lies outside the {width}x{height} frame")
        if pt["type"] == "contact":
            contacts.setdefault(f - start, []).append((x, y))
        elif pt["type"] == "tool_tip":
            tipped.setdefault(f - start, []).append((x, y))
    crowded = sorted(t for t, ps in contacts.items() if len(ps) > MAX_CONTACTS)
    if crowded:
        raise ContractError(f"{jat}: field points: frame {crowded[0] + start} has {len(contacts[crowded[0]])} "
                            f"contact points; the contract has at most {MAX_CONTACTS}")
    return contacts, tipped


def import_contract(index, root, settings: ContractImportConfig, tools: dict, actions: dict,
                    concurrent: bool) -> Imported:
    """Read an index CSV, its clip JSONs and clips (under `root`) into events (module docstring).

    `settings`: params importer.affordtissue; `tools`, `actions`: the vocabulary as
    {config.normal_name(source name): tool or action} (ImporterConfig.tool_names/action_names).
    `concurrent` (params importer.concurrent): a clip with contact points from its onset on (to
    action_range.end where given) also gives a concurrent event `<event id>-c` on those frames.
    """
    index, root = Path(index), Path(root)
    if not root.is_dir():
        raise ContractError(f"data.root {root} is not a folder")
    rows = read_index(index)
    resolve = _Resolver(index, root, reroot_prefix(rows, settings.reroot))
    events, tracks, tips = [], {}, {}
    skipped, per_pair, seen, case_split = Counter(), Counter(), {}, {}
    for i, raw in rows:
        case, stem = (raw.get("case_dir") or "").strip(), (raw.get("clip_stem") or "").strip()
        for name, value in (("case_dir", case), ("clip_stem", stem)):
            if not value:
                raise ContractError(f"{index}: row {i} field {name}: missing value")
        clip = f"{case}/{stem}"
        at = f"{index}: row {i} (clip {clip})"
        if clip in seen:
            raise ContractError(f"{at}: duplicate clip (first on row {seen[clip]})")
        seen[clip] = i
        start = _int(raw["start_frame"], f"{at} field start_frame")
        end = _int(raw["end_frame"], f"{at} field end_frame")
        if start < 0 or end < start:
            raise ContractError(f"{at} field end_frame: clip frames [{start}, {end}] are not a range of frames >= 0")
        n = end - start + 1
        if _int(raw["clip_num_frames"], f"{at} field clip_num_frames") != n:
            raise ContractError(f"{at} field clip_num_frames: {raw['clip_num_frames']} frames, but "
                                f"start_frame {start} .. end_frame {end} holds {n}")
        fps = _float(raw["video_fps"], f"{at} field video_fps")
        if fps <= 0:
            raise ContractError(f"{at} field video_fps: must be positive, got {fps:g}")
        split = (raw.get("split_name") or "").strip()
        if split and split not in SPLITS:
            raise ContractError(f"{at} field split_name: unknown split {split!r}; valid: {', '.join(SPLITS)}")
        cols = ("mp4_path", "frames_dir") if settings.prefer == "mp4" else ("frames_dir", "mp4_path")
        named = [c for c in cols if (raw.get(c) or "").strip()]
        if not named:
            raise ContractError(f"{at}: neither mp4_path nor frames_dir names the clip")
        col = named[0]
        video = resolve(raw[col].strip(), i, clip, col)
        if col == "frames_dir":
            _check_frames_dir(video, n, f"{at} field frames_dir")
        jname = (raw.get("json_path") or "").strip()
        if not jname:
            raise ContractError(f"{at} field json_path: missing value")
        jpath = resolve(jname, i, clip, "json_path")
        try:
            with FrameSource.open(video) as src:
                height, width = src.size
        except VideoReadError as e:
            raise ContractError(f"{at} field {col}: {e}") from None
        jat = f"{jpath} (clip {clip})"
        doc = _json(jpath, jat)
        names = {}
        for name in ("tool", "action"):
            if not isinstance(doc.get(name), str) or not doc[name].strip():
                raise ContractError(f"{jat}: field {name!r} missing (expected a string)")
            names[name] = doc[name]
        tool = tools.get(normal_name(names["tool"]))
        action = actions.get(normal_name(names["action"]))
        if (action, tool) not in PAIRS:
            what = f"{names['tool']!r}/{names['action']!r}"
            if settings.on_unknown_pair == "skip":
                skipped[f"unknown_pair:{normal_name(names['tool'])}/{normal_name(names['action'])}"] += 1
                continue
            got = f" (maps to {tool}/{action})" if tool and action else ""
            raise ContractError(f"{jat}: fields tool/action: {what}{got} is not one of the six pairs "
                                f"({', '.join(PAIR_NAMES)}); add the names to importer.tools / importer.actions, "
                                f"or set importer.affordtissue.on_unknown_pair: skip")
        aff, act = _ranges(doc, jat, start, end)
        contacts, tipped = _points(doc, jat, start, end, width, height)
        first, onset = aff["start"] - start, act["start"] - start
        last = min(aff["end"], act["start"] - 1) - start
        targets = [t for t in sorted(contacts) if first <= t <= last]
        if not targets:
            if settings.on_no_target == "skip":
                skipped["no_contact_in_target_range"] += 1
                continue
            raise ContractError(f"{jat}: field points: no contact point in the target frames [{first + start}, "
                                f"{last + start}] (affordance_range up to action_range.start - 1); set "
                                f"importer.affordtissue.on_no_target: skip to skip such clips")
        track = np.full((n, 4, 2), np.nan, np.float32)
        for t, ps in contacts.items():
            track[t] = ordered_polygon(np.asarray(ps, np.float32))
        eid = f"{case}_{stem}"
        if eid in tracks:
            raise ContractError(f"{at}: event id {eid!r} (case_dir + '_' + clip_stem) repeats another row's")
        tracks[eid] = track
        if tipped:
            tip = np.full((n, 2), np.nan, np.float32)
            for t, ps in tipped.items():
                tip[t] = np.asarray(ps, np.float32).mean(axis=0)
            tips[eid] = tip
        if settings.splits == "index":
            prev = case_split.setdefault(case, (split, i))
            if prev[0] != split:
                raise ContractError(f"{at} field split_name: case {case!r} is in split {split or '(none)'!r} here "
                                    f"and in {prev[0] or '(none)'!r} on row {prev[1]}; splits are by case "
                                    f"(importer.affordtissue.splits: by_case assigns them from the split params)")
        annot = targets[-1]
        source = (raw.get("source") or "").strip() or _source_of(case)
        events.append(Event(
            event_id=eid, case_id=case, source=source, video=str(video), fps=fps, width=width, height=height,
            tool=tool, action=action, onset_frame=onset, first_frame=first, annot_frame=annot,
            keypoints=tuple((float(x), float(y)) for x, y in track[annot]),
            split=split if settings.splits == "index" else "", last_frame=last))
        per_pair[f"{action}-{tool}"] += 1
        if concurrent:
            act_end = doc["action_range"].get("end")
            stop = (act_end if isinstance(act_end, int) and not isinstance(act_end, bool) else end) - start
            during = [t for t in sorted(contacts) if onset <= t <= stop]
            if not during:  # no contact point from the onset on: no concurrent event
                continue
            tracks[f"{eid}-c"] = track
            events.append(dataclasses.replace(
                events[-1], event_id=f"{eid}-c", first_frame=during[0], last_frame=during[-1],
                annot_frame=during[0], keypoints=tuple((float(x), float(y)) for x, y in track[during[0]]),
                kind="concurrent"))
    summary = {"source": "affordtissue", "index": str(index), "clips": len(rows),
               "events": sum(e.kind == "onset" for e in events),
               "cases": len({e.case_id for e in events}),
               "events_per_pair": {p: per_pair.get(p, 0) for p in PAIR_NAMES},
               "skipped": dict(sorted(skipped.items()))}
    if concurrent:
        summary["concurrent_events"] = sum(e.kind == "concurrent" for e in events)
    if not events:
        raise ContractError(f"{index}: no events imported from {len(rows)} clips (skipped: {summary['skipped']})")
    return Imported(events, tracks, tips, summary)
