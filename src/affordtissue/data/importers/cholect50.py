"""CholecT50 label files and frame folders -> an AffordTissue event manifest.

CholecT50 (Nwoye et al., MedIA 2022) labels 1 fps frames with action triplets
<instrument, verb, target>; each label row is
`[triplet_id, instrument_id, conf, bx, by, bw, bh, verb_id, target_id, conf, tx, ty, tw, th, phase_id]`
with (bx, by, bw, bh) a box over the instrument tip, normalised to the frame (-1: absent).

How rows become events:
- pair: instrument + verb, mapped through params' vocabulary (importer.tools, importer.actions),
  must name one of the six pairs of `constants.PAIRS` (grasper, hook, scissors, clipper x
  dissect, grasp, clip, cut); any other triplet (retract, coagulate, bipolar, irrigator,
  hook-cut, ...) is skipped and counted as `unmapped:<instrument>-<verb>`.
- onset: a labelled frame where an instrument starts a verb, i.e. with no label of the same
  instrument and verb in the `quiet_s` seconds before it (in a sparse folder, from the frame shown
  `quiet_s` before it: a gap shows the last earlier frame). Labels of one action separated by
  shorter gaps (the 1 fps labels are sparse) are one action, whatever its target; so the
  pre-action range (`anticipation_s` <= `quiet_s`) never holds a labelled frame of the action the
  model is asked to anticipate. Each row of that instrument and verb at the onset frame is one
  event (two graspers starting together are two events).
- target polygon: the four corners of the row's tip box at the onset (normalised -> pixels of the
  frame size read from the images, clipped to the frame).
- pre-action range: `first_frame = max(first frame on disk, onset - round(anticipation_s * fps))`,
  and it must hold at least one frame on disk (else `no_pre_action_on_disk`). Frames are not
  required at the onset itself: the model never sees frames from onset on.

Onsets are found from every label in the file, frames on disk or not (an action that started
before the frames on disk has its true onset there, not a fake one at the first frame on disk);
labelled frames without an image are counted (`label_frames_not_on_disk`), never an error.
Manifest fields: case_id = video id (VIDxx), video = the frames folder, fps from the label file
(1), width/height from the images, source = "cholect50", annot_frame = onset, no track.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from affordtissue.config import normal_name
from affordtissue.constants import PAIR_NAMES, PAIRS, SPLITS
from affordtissue.data.importers.contract import Imported
from affordtissue.data.manifest import Event, load_manifest, training_only, write_manifest
from affordtissue.io.atomic import replacing
from affordtissue.io.video import FrameSource, VideoReadError, scan_frame_folder

log = logging.getLogger(__name__)

# CholecT50 category names (used when a label file has no `categories`).
INSTRUMENTS = {0: "grasper", 1: "bipolar", 2: "hook", 3: "scissors", 4: "clipper", 5: "irrigator"}
VERBS = {0: "grasp", 1: "retract", 2: "dissect", 3: "coagulate", 4: "clip", 5: "cut", 6: "aspirate",
         7: "irrigate", 8: "pack", 9: "null_verb"}


@dataclass
class LabelFile:
    """One video's labels: frame -> label rows, and the category names."""

    path: Path
    video_id: str
    fps: float
    frames: dict            # int frame -> list of rows (15 numbers each)
    instruments: dict       # id -> name
    verbs: dict
    targets: dict


@dataclass(frozen=True)
class Onset:
    """A labelled frame where an instrument starts a verb, and the label row it starts with."""

    frame: int
    row: tuple

    @property
    def triplet(self) -> int:
        return int(self.row[0])

    @property
    def instrument(self) -> int:
        return int(self.row[1])

    @property
    def verb(self) -> int:
        return int(self.row[7])


def _names(cats: dict, key: str, default: dict) -> dict:
    got = cats.get(key) if isinstance(cats, dict) else None
    return {int(k): str(v) for k, v in got.items()} if isinstance(got, dict) else dict(default)


def _label_row(path: Path, frame, k: int, row) -> list:
    if not isinstance(row, list) or len(row) != 15:
        n = len(row) if isinstance(row, list) else type(row).__name__
        raise ValueError(f"{path}: frame {frame} label row {k}: {n} values, expected 15 "
                         f"[triplet, instrument, conf, bx, by, bw, bh, verb, target, conf, tx, ty, tw, th, phase]")
    for j, v in enumerate(row):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{path}: frame {frame} label row {k} value {j}: {v!r} is not a finite number")
    return row


def read_label_file(path: str | Path) -> LabelFile:
    """Parse a CholecT50 label JSON (`{"video": 70, "fps": 1, "annotations": {frame: rows}}`);
    ValueError naming the file (and frame, row, value) for anything else."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable CholecT50 label file ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("annotations"), dict):
        raise ValueError(f"{path}: no 'annotations' mapping; not a CholecT50 label file")
    fps = data.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise ValueError(f"{path}: field 'fps' = {fps!r}: expected the labels' positive frame rate (CholecT50: 1)")
    m = re.fullmatch(r"(VID\d+)", path.stem)
    if m:
        video_id = m.group(1)
    elif isinstance(data.get("video"), int) and not isinstance(data.get("video"), bool):
        video_id = f"VID{data['video']:02d}"
    else:
        raise ValueError(f"{path}: neither the file name (VIDnn.json) nor field 'video' names the video")
    frames = {}
    for k, rows in data["annotations"].items():
        try:
            frame = int(k)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: annotation key {k!r} is not a frame number") from None
        if not isinstance(rows, list):
            raise ValueError(f"{path}: frame {k}: expected a list of label rows, got {rows!r}")
        frames[frame] = [_label_row(path, k, j, r) for j, r in enumerate(rows)]
    cats = data.get("categories", {})
    return LabelFile(path, video_id, float(fps), frames,
                     _names(cats, "instrument", INSTRUMENTS), _names(cats, "verb", VERBS),
                     _names(cats, "target", {}))


def _box(row) -> tuple | None:
    bx, by, bw, bh = (float(v) for v in row[3:7])
    return None if min(bx, by, bw, bh) < 0 or bw <= 0 or bh <= 0 else (bx, by, bw, bh)


def _box_polygon(row, width: int, height: int) -> tuple | str:
    """The row's tip box as 4 corners in pixels (clipped to the frame), or the reason it has none."""
    box = _box(row)
    if box is None:
        return "no_tip_box"
    bx, by, bw, bh = box
    x1, x2 = (min(max(v * width, 0.0), width) for v in (bx, bx + bw))
    y1, y2 = (min(max(v * height, 0.0), height) for v in (by, by + bh))
    if x2 - x1 < 1 or y2 - y1 < 1:
        return "box_outside_frame"
    return ((x1, y1), (x2, y1), (x2, y2), (x1, y2))


def _concurrent_events(lf: LabelFile, onsets: list, on_disk: set, folder: Path, width: int, height: int,
                       tools: dict, actions: dict, split: str) -> list[Event]:
    """A concurrent event per label row of a mapped pair on a labelled frame on disk: target frame
    and annotated frame that frame, the region its tip box, the onset that of the action it
    continues (the latest onset of its instrument and verb at or before it)."""
    starts: dict[tuple[int, int], list[int]] = {}
    for on in onsets:
        starts.setdefault((on.instrument, on.verb), []).append(on.frame)
    out, ids = [], Counter()
    for f in sorted(lf.frames):
        if f not in on_disk:
            continue
        for row in lf.frames[f]:
            triplet, inst_id, verb_id = int(row[0]), int(row[1]), int(row[7])
            if min(triplet, inst_id, verb_id) < 0:
                continue
            tool = tools.get(normal_name(lf.instruments.get(inst_id, str(inst_id))))
            action = actions.get(normal_name(lf.verbs.get(verb_id, str(verb_id))))
            keypoints = _box_polygon(row, width, height)
            if (action, tool) not in PAIRS or isinstance(keypoints, str):
                continue
            onset = max(o for o in starts[(inst_id, verb_id)] if o <= f)
            base = f"{lf.video_id}-{f:06d}-{action}-{tool}-t{triplet}-c"
            ids[base] += 1
            out.append(Event(
                event_id=base if ids[base] == 1 else f"{base}{ids[base]}", case_id=lf.video_id,
                source="cholect50", video=str(folder.resolve()), fps=lf.fps, width=width, height=height,
                tool=tool, action=action, onset_frame=onset, first_frame=f, last_frame=f, annot_frame=f,
                keypoints=keypoints, split=split, kind="concurrent"))
    return out


def action_onsets(frames: dict, quiet: int, on_disk=None) -> list[Onset]:
    """Onsets of (instrument, verb) actions: each labelled frame f with no label of the same
    instrument and verb from `f - quiet` on, with every such row of that frame.

    `on_disk`: the sorted frame numbers of a sparse folder. There a missing frame shows the last
    earlier one, so the quiet time starts at the frame shown at `f - quiet`, not at `f - quiet`:
    the frames a model sees before the onset never show a label of the action.
    """
    import bisect

    def shown(t: int) -> int:
        if on_disk is None:
            return t
        i = bisect.bisect_right(on_disk, t)
        return on_disk[i - 1] if i else t

    last_seen: dict[tuple[int, int], int] = {}
    out = []
    for f in sorted(frames):
        rows = [r for r in frames[f] if int(r[0]) >= 0 and int(r[1]) >= 0 and int(r[7]) >= 0]
        by_action: dict[tuple[int, int], list] = {}
        for r in rows:
            by_action.setdefault((int(r[1]), int(r[7])), []).append(r)
        for key, rs in by_action.items():
            if key not in last_seen or last_seen[key] < shown(f - quiet):
                out += [Onset(f, tuple(r)) for r in rs]
            last_seen[key] = f
    return out


def tool_positions(labels, tools: dict) -> dict:
    """{video id: {tool: {frame: (x, y)}}}: where each mapped instrument's tip box is centred on
    each labelled frame (any verb), as fractions of the frame (the mean where it has two rows):
    the "where the tool is now" reference of `affordtissue lovo`."""
    out: dict = {}
    for path in _label_paths(labels):
        lf = read_label_file(path)
        acc: dict = {}
        for f, rows in lf.frames.items():
            for row in rows:
                tool = tools.get(normal_name(lf.instruments.get(int(row[1]), str(row[1]))))
                box = _box(row)
                if tool is None or box is None or int(row[1]) < 0:
                    continue
                bx, by, bw, bh = box
                acc.setdefault(tool, {}).setdefault(f, []).append((bx + bw / 2, by + bh / 2))
        out[lf.video_id] = {t: {f: tuple(np.mean(v, axis=0).tolist()) for f, v in frames.items()}
                            for t, frames in acc.items()}
    return out


def find_frames_folder(frames_root: str | Path, video_id: str) -> Path | None:
    """<root>/<VIDxx>/frames, <root>/<VIDxx>, or <root> itself when it is named VIDxx/frames."""
    root = Path(frames_root)
    for cand in (root / video_id / "frames", root / video_id):
        if cand.is_dir() and any(p.suffix.lower() in (".png", ".jpg", ".jpeg") for p in cand.iterdir()):
            return cand
    if root.name == "frames" and root.parent.name == video_id and root.is_dir():
        return root
    return None


def _label_paths(labels) -> list[Path]:
    """Each label JSON given, or found (recursively) in a given folder."""
    out = []
    for item in [labels] if isinstance(labels, (str, Path)) else labels:
        p = Path(item)
        if p.is_dir():
            out += [q for q in sorted(p.rglob("*.json")) if not q.name.startswith(".")]
        elif p.is_file():
            out.append(p)
        else:
            raise FileNotFoundError(f"{p}: CholecT50 label file or folder not found")
    return out


def read_cholect50(labels, frames_root: str | Path, *, anticipation_s: float, quiet_s: float,
                   missing_frames: str, splits: dict, on_bad_label_file: str, tools: dict,
                   actions: dict, concurrent: bool) -> Imported:
    """CholecT50 action events (module docstring) as an `Imported` (no tracks, no tips).

    `labels`: label JSON files and/or folders holding them (searched recursively). Every JSON
    found must be a label file: one that is not is an error naming it, or with
    `on_bad_label_file: skip` skipped and named in the summary. `frames_root`: folder holding
    <VIDxx>/frames (or <VIDxx>) image folders named by frame number. `missing_frames`: `hold`
    reads the sparse frame folders of the public snapshot (decode must use the same policy),
    `error` refuses a folder with a gap. `splits`: {video id: train|val|test} naming every video
    imported ({}: the pipeline's split params assign them). `quiet_s`: seconds without a label of
    an instrument's verb before its onset (at least `anticipation_s`). `tools`, `actions`: the
    vocabulary, {config.normal_name(name): tool or action}; other names are counted as unmapped.
    `concurrent` (params importer.concurrent): also a concurrent event per labelled row of a pair
    on a frame on disk (`_concurrent_events`), training data for the frames during actions.
    """
    if not (math.isfinite(anticipation_s) and anticipation_s > 0):
        raise ValueError(f"anticipation_s must be a positive number, got {anticipation_s}")
    if not (math.isfinite(quiet_s) and quiet_s >= anticipation_s):
        raise ValueError(f"quiet_s {quiet_s} is shorter than anticipation_s {anticipation_s}: the "
                         f"pre-action range could hold labels of the action it anticipates")
    bad = {v: s for v, s in splits.items() if s not in SPLITS}
    if bad:
        raise ValueError(f"splits: unknown splits {bad}; choose from {list(SPLITS)}")
    files, bad_files = [], {}
    for p in _label_paths(labels):
        try:
            files.append(read_label_file(p))
        except ValueError as e:
            if on_bad_label_file != "skip":
                raise ValueError(f"{e} (importer.cholect50.on_bad_label_file: skip skips such files)") from None
            bad_files[str(p)] = str(e)
            log.warning("skipping label file %s: %s", p, e)
    seen = {}
    for lf in files:
        if lf.video_id in seen:
            raise ValueError(f"{lf.path}: video {lf.video_id} already labelled by {seen[lf.video_id]}")
        seen[lf.video_id] = lf.path
    if not files:
        raise ValueError(f"no CholecT50 label files in {labels}" + (f" ({len(bad_files)} skipped as bad)" if bad_files else ""))
    unknown = sorted(set(splits) - set(seen))
    if unknown:
        raise ValueError(f"splits name {unknown}, which no label file labels (videos: {sorted(seen)})")

    events: list[Event] = []
    skipped, per_pair = Counter(), Counter()
    summary = {"source": "cholect50", "videos": len(files), "videos_skipped": {}, "label_files_skipped": bad_files,
               "label_frames": 0, "label_frames_not_on_disk": 0, "onsets": 0}
    for lf in sorted(files, key=lambda x: x.video_id):
        summary["label_frames"] += len(lf.frames)
        folder = find_frames_folder(frames_root, lf.video_id)
        if folder is None:
            summary["videos_skipped"][lf.video_id] = f"no frames folder under {frames_root}"
            log.warning("%s: no frames folder under %s; video skipped", lf.video_id, frames_root)
            continue
        try:
            indices, _ = scan_frame_folder(folder, missing_frames)
            with FrameSource.open(folder, missing_frames=missing_frames) as src:
                height, width = src.size
        except VideoReadError as e:
            summary["videos_skipped"][lf.video_id] = str(e)
            log.warning("%s: video skipped: %s", lf.video_id, e)
            continue
        if splits and lf.video_id not in splits:
            raise ValueError(f"splits name no split for {lf.video_id} (given: {sorted(splits)})")
        first, last, on_disk = indices[0], indices[-1], set(indices)
        summary["label_frames_not_on_disk"] += sum(1 for f in lf.frames if f not in on_disk)
        window = max(1, int(round(anticipation_s * lf.fps)))
        onsets = action_onsets(lf.frames, int(round(quiet_s * lf.fps)), indices)
        summary["onsets"] += len(onsets)
        ids = Counter()
        for on in onsets:
            inst = lf.instruments.get(on.instrument, str(on.instrument))
            verb = lf.verbs.get(on.verb, str(on.verb))
            tool, action = tools.get(normal_name(inst)), actions.get(normal_name(verb))
            if (action, tool) not in PAIRS:
                skipped[f"unmapped:{inst}-{verb}"] += 1
                continue
            onset = on.frame
            first_frame = max(first, onset - window)
            if not (first_frame < onset <= last):
                skipped["no_pre_action_on_disk"] += 1
                continue
            keypoints = _box_polygon(on.row, width, height)
            if isinstance(keypoints, str):
                skipped[keypoints] += 1
                continue
            base = f"{lf.video_id}-{onset:06d}-{action}-{tool}-t{on.triplet}"
            ids[base] += 1
            eid = base if ids[base] == 1 else f"{base}-{ids[base]}"
            events.append(Event(
                event_id=eid, case_id=lf.video_id, source="cholect50", video=str(folder.resolve()),
                fps=lf.fps, width=width, height=height, tool=tool, action=action, onset_frame=onset,
                first_frame=first_frame, annot_frame=onset, keypoints=keypoints,
                split=splits.get(lf.video_id, "")))
            per_pair[f"{action}-{tool}"] += 1
        if concurrent:
            n_conc = len(events)
            events += _concurrent_events(lf, onsets, on_disk, folder, width, height, tools, actions,
                                         splits.get(lf.video_id, ""))
            summary["concurrent_events"] = summary.get("concurrent_events", 0) + len(events) - n_conc

    summary["events"] = sum(e.kind == "onset" for e in events)
    summary["events_per_pair"] = {p: per_pair.get(p, 0) for p in PAIR_NAMES}
    summary["skipped"] = dict(sorted(skipped.items()))
    summary["anticipation_s"] = anticipation_s
    summary["quiet_s"] = quiet_s
    summary["missing_frames"] = missing_frames
    if not events:
        raise ValueError(f"no events found. Summary: {json.dumps(summary)}")
    return Imported(events, summary=summary)


def import_cholect50(labels, frames_root: str | Path, out_manifest: str | Path, **settings) -> dict:
    """`read_cholect50(labels, frames_root, **settings)` written as the manifest `out_manifest`
    (validated before it replaces a previous one); returns the summary."""
    imported = read_cholect50(labels, frames_root, **settings)
    imported = dataclasses.replace(imported, events=training_only(imported.events))
    out_manifest = Path(out_manifest)
    out_manifest.parent.mkdir(parents=True, exist_ok=True)
    with replacing(out_manifest) as tmp:
        write_manifest(imported.events, tmp)
        load_manifest(tmp, root=frames_root)  # the manifest must pass the pipeline's validator
    summary = dict(imported.summary, manifest=str(out_manifest))
    return summary


def format_summary(s: dict) -> str:
    lines = [f"CholecT50 import: {s['events']} events from {s['videos']} videos "
             f"({s['onsets']} action onsets, {s['label_frames']} labelled frames, "
             f"{s['label_frames_not_on_disk']} of them not on disk) -> {s.get('manifest')}",
             "events per pair:"]
    lines += [f"  {p:18s} {n}" for p, n in s["events_per_pair"].items()]
    lines.append("skipped onsets by reason:")
    lines += [f"  {r:30s} {n}" for r, n in s["skipped"].items()] or ["  (none)"]
    lines += [f"video skipped: {v}: {why}" for v, why in s["videos_skipped"].items()]
    return "\n".join(lines)
