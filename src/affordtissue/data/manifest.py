"""The event manifest (docs/design.md section 3): one row per annotated tool-action event.

A manifest is a CSV or JSONL file; the import stage writes it from any source (pipeline/ingest.py)
and decode reads it. Paths inside it are relative to the manifest's folder, and every video must
resolve (`..` and symlinks followed) inside the data root: params `data.root`, the folder DVC
hashes for the import and decode stages, or the manifest's folder when no root is given. A file
outside it would change without DVC noticing, so it is an error. Track and tips files must lie
there too, or, for the import stage's own manifest (`own_files=True`), in the manifest's folder,
which is that stage's DVC output.
Fields (CSV keypoints are JSON text):

| field | meaning |
|---|---|
| event_id | unique id of the event |
| case_id | the procedure; the split unit |
| source | dataset name (synthetic, cholect50, ...) |
| video | a video file or a folder of frames (sorted by name) |
| fps | frames per second of the video (or of the frame folder) |
| width, height | frame size in pixels |
| tool, action | one of the six pairs of `constants.PAIRS` |
| onset_frame | first frame of the action |
| first_frame | first usable pre-action frame (target frames are in [first_frame, onset_frame)) |
| last_frame | optional: the last target frame (at most onset_frame - 1, the default) |
| annot_frame | the frame the keypoints were annotated on |
| keypoints | 4 points [[x, y], ...] in pixels of the annotated frame |
| track | optional: a .npy (n_frames, 4, 2) of the keypoints in every frame's coordinates, or a .npz holding that array under the event's id; a frame whose row is all NaN has no annotation and is no target frame |
| tips | optional: a .npy (n_frames, 2) of the acting tool's tip (x, y px) per frame, NaN where unknown, or a .npz holding it under the event's id (the safety monitor's evaluation reads it) |
| split | optional: train / val / test; assigned by case when the column is absent |
| kind | optional: `onset` (the default: target frames before the onset) or `concurrent`: a frame during the action, labelled with the same kind of region (target frames in [first_frame, last_frame], from onset_frame on); training data only, never scored |
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import tempfile
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from affordtissue.constants import ACTIONS, PAIRS, SPLITS, TOOLS

FIELDS = (
    "event_id", "case_id", "source", "video", "fps", "width", "height", "tool", "action",
    "onset_frame", "first_frame", "last_frame", "annot_frame", "keypoints", "track", "tips", "split", "kind",
)
OPTIONAL = ("last_frame", "track", "tips", "split", "kind")
KINDS = ("onset", "concurrent")


class ManifestError(ValueError):
    """A manifest row is invalid; the message names the file, the row and the field."""


@dataclass(frozen=True)
class Event:
    event_id: str
    case_id: str
    source: str
    video: str          # absolute path
    fps: float
    width: int
    height: int
    tool: str
    action: str
    onset_frame: int
    first_frame: int
    annot_frame: int
    keypoints: tuple    # ((x, y),) * 4, pixels of the annotated frame
    track: str = ""     # absolute path or ""
    tips: str = ""      # absolute path or ""
    split: str = ""
    last_frame: int | None = None   # last target frame; None: onset_frame - 1
    kind: str = "onset"             # onset | concurrent (manifest docstring)

    def __post_init__(self):
        if self.last_frame is None:
            object.__setattr__(self, "last_frame", self.onset_frame - 1)

    @property
    def pair(self) -> int:
        return PAIRS.index((self.action, self.tool))


def _err(path, row, fieldname, msg) -> ManifestError:
    return ManifestError(f"{path}: row {row}: field {fieldname!r}: {msg}")


def _read_rows(path: Path) -> list[dict]:
    try:
        return _read_rows_utf8(path)
    except UnicodeDecodeError as e:
        line = path.read_bytes()[:e.start].count(b"\n") + 1
        raise ManifestError(f"{path}: line {line}: not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset "
                            f"{e.start}); save the manifest as UTF-8") from None


def _read_rows_utf8(path: Path) -> list[dict]:
    if path.suffix.lower() in (".jsonl", ".json"):
        rows = []
        with open(path, encoding="utf-8") as f:
            for i, line in enumerate(f, start=1):
                if not line.strip():
                    continue
                try:
                    rows.append((i, json.loads(line)))
                except json.JSONDecodeError as e:
                    raise ManifestError(f"{path}: row {i}: not valid JSON ({e})") from None
        return rows
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        # Row numbers count the header as row 1, as a spreadsheet shows them.
        return [(i, dict(r)) for i, r in enumerate(reader, start=2)]


@dataclass(frozen=True)
class _Root:
    path: Path      # resolved
    shown: str      # as given, for messages
    label: str      # "data.root" or "the manifest's folder"
    side: Path | None = None   # resolved folder track and tips files may also lie in


def _contained(path: Path, i: int, raw: dict, name: str, root: _Root) -> Path:
    """The resolved path of field `name`; an error when it resolves outside the root."""
    given = str(raw[name])
    resolved = (path.parent / given).resolve()
    side = root.side is not None and name != "video" and resolved.is_relative_to(root.side)
    if not (resolved.is_relative_to(root.path) or side):
        via = "" if str(resolved) == given else f" (it resolves to {resolved})"
        what = {"video": "videos", "track": "tracks"}.get(name, f"{name} files")
        raise ManifestError(
            f"{path}: row {i} (event {str(raw.get('event_id'))!r}) field {name}: {given} resolves outside "
            f"{root.label} {root.shown}{via}; put the {what} under it")
    return resolved


def _parse_row(path: Path, i: int, raw: dict, root: _Root | None = None) -> Event:
    base = path.parent
    if root is None:
        root = _Root(base.resolve(), str(base), "the manifest's folder")
    missing = [k for k in FIELDS if k not in OPTIONAL and (k not in raw or raw[k] in (None, ""))]
    if missing:
        raise _err(path, i, missing[0], "missing value")
    unknown = sorted(set(raw) - set(FIELDS))
    if unknown:
        raise _err(path, i, unknown[0], f"unknown field; known fields: {', '.join(FIELDS)}")

    def num(name, kind):
        try:
            v = float(raw[name])
        except (TypeError, ValueError):
            raise _err(path, i, name, f"not a number: {raw[name]!r}") from None
        if not math.isfinite(v):  # NaN passes every comparison check below
            raise _err(path, i, name, f"not a finite number: {raw[name]!r}")
        v = int(v) if kind is int else kind(v)
        if kind is int and float(raw[name]) != int(float(raw[name])):
            raise _err(path, i, name, f"not an integer: {raw[name]!r}")
        return v

    tool, action = str(raw["tool"]), str(raw["action"])
    if tool not in TOOLS:
        raise _err(path, i, "tool", f"unknown tool {tool!r}; valid: {', '.join(TOOLS)}")
    if action not in ACTIONS:
        raise _err(path, i, "action", f"unknown action {action!r}; valid: {', '.join(ACTIONS)}")
    if (action, tool) not in PAIRS:
        valid = ", ".join(f"{t}/{a}" for a, t in PAIRS)
        raise _err(path, i, "action", f"{tool}/{action} is not one of the six pairs ({valid})")
    fps, width, height = num("fps", float), num("width", int), num("height", int)
    if fps <= 0:
        raise _err(path, i, "fps", f"must be positive, got {fps}")
    if width <= 0 or height <= 0:
        raise _err(path, i, "width", f"frame size must be positive, got {width}x{height}")
    onset, first, annot = num("onset_frame", int), num("first_frame", int), num("annot_frame", int)
    if first < 0:
        raise _err(path, i, "first_frame", f"must be >= 0, got {first}")
    kind = str(raw.get("kind") or "onset")
    if kind not in KINDS:
        raise _err(path, i, "kind", f"unknown kind {kind!r}; valid: {', '.join(KINDS)}")
    if kind == "onset" and onset <= first:
        raise _err(path, i, "onset_frame",
                   f"onset {onset} is not after the first pre-action frame {first}")
    if kind == "concurrent" and first < onset:
        raise _err(path, i, "first_frame", f"a concurrent event's target frames start at the onset or later; "
                                           f"first_frame {first} is before onset_frame {onset}")
    if annot < 0:
        raise _err(path, i, "annot_frame", f"must be >= 0, got {annot}")
    last = onset - 1
    if kind == "concurrent" and raw.get("last_frame") in (None, ""):
        raise _err(path, i, "last_frame", "missing value (a concurrent event names its last target frame)")
    if raw.get("last_frame") not in (None, ""):
        last = num("last_frame", int)
        if kind == "onset" and not first <= last < onset:
            raise _err(path, i, "last_frame", f"last target frame {last} is not in [first_frame {first}, "
                                              f"onset_frame {onset})")
        if kind == "concurrent" and last < first:
            raise _err(path, i, "last_frame", f"last target frame {last} is before first_frame {first}")

    kp = raw["keypoints"]
    if isinstance(kp, str):
        try:
            kp = json.loads(kp)
        except json.JSONDecodeError:
            raise _err(path, i, "keypoints", f"not JSON: {kp!r}") from None
    try:
        pts = tuple((float(p[0]), float(p[1])) for p in kp)
        ok = len(pts) == 4 and all(len(p) == 2 for p in kp)
    except (TypeError, ValueError, IndexError):
        ok = False
    if not ok:
        raise _err(path, i, "keypoints", f"expected 4 points [[x, y], ...], got {raw['keypoints']!r}")
    for x, y in pts:
        if not (math.isfinite(x) and math.isfinite(y)):
            raise _err(path, i, "keypoints", f"point ({x}, {y}) is not finite")
        if not (0 <= x <= width and 0 <= y <= height):
            raise _err(path, i, "keypoints",
                       f"point ({x}, {y}) lies outside the {width}x{height} frame")

    video = _contained(path, i, raw, "video", root)
    if not video.exists():
        raise _err(path, i, "video", f"not found: {video}")
    def optional_file(name: str) -> str:
        if not raw.get(name):
            return ""
        f = _contained(path, i, raw, name, root)
        if not f.exists():
            raise _err(path, i, name, f"not found: {f}")
        return str(f)

    track, tips = optional_file("track"), optional_file("tips")
    split = str(raw.get("split") or "")
    if split and split not in SPLITS:
        raise _err(path, i, "split", f"unknown split {split!r}; valid: {', '.join(SPLITS)}")
    if kind == "concurrent" and split not in ("", "train"):
        raise _err(path, i, "split", f"a concurrent event is training data; split {split!r} would score it")
    return Event(
        event_id=str(raw["event_id"]), case_id=str(raw["case_id"]), source=str(raw["source"]),
        video=str(video), fps=fps, width=width, height=height, tool=tool, action=action,
        onset_frame=onset, first_frame=first, last_frame=last, annot_frame=annot, keypoints=pts,
        track=track, tips=tips, split=split, kind=kind,
    )


def assign_splits(case_ids, seed: int, fractions: dict) -> dict[str, str]:
    """Deterministic case -> split: cases ordered by a seeded hash, cut by the fractions."""
    cases = sorted(set(case_ids), key=lambda c: hashlib.sha256(f"{seed}:{c}".encode()).hexdigest())
    total = sum(fractions.get(s, 0.0) for s in SPLITS)
    n = len(cases)
    n_train = round(n * fractions.get("train", 0.0) / total)
    n_val = round(n * fractions.get("val", 0.0) / total)
    if n >= 3:  # every split gets at least one case when there are enough
        n_train = min(max(n_train, 1), n - 2)
        n_val = min(max(n_val, 1), n - n_train - 1)
    out = {}
    for k, c in enumerate(cases):
        out[c] = "train" if k < n_train else "val" if k < n_train + n_val else "test"
    return out


def load_manifest(path: str | Path, split_seed: int = 0, split_fractions: dict | None = None,
                  root: str | Path | None = None, own_files: bool = False,
                  keep_splits: bool = False) -> list[Event]:
    """Read and validate every row; assign splits by case where the manifest has none (unless
    `keep_splits`: then rows without a split keep none).

    `root` (params `data.root`): the folder every video and track must resolve inside;
    None takes the manifest's folder. `own_files`: track and tips files may also lie in the
    manifest's folder (the import stage's output, which DVC tracks as a whole).
    """
    path = Path(path)
    if not path.exists():
        raise ManifestError(f"{path}: manifest not found")
    if root is None:
        where = _Root(path.parent.resolve(), str(path.parent), "the manifest's folder")
    else:
        if not Path(root).is_dir():
            raise ManifestError(f"{path}: data.root {root} is not a folder")
        where = _Root(Path(root).resolve(), str(root), "data.root")
    if own_files:
        where = replace(where, side=path.parent.resolve())
    rows = _read_rows(path)
    if not rows:
        raise ManifestError(f"{path}: manifest has no rows")
    events, seen, case_split = [], {}, {}
    for i, raw in rows:
        ev = _parse_row(path, i, raw, where)
        if ev.event_id in seen:
            raise _err(path, i, "event_id", f"duplicate event id {ev.event_id!r} (first on row {seen[ev.event_id]})")
        seen[ev.event_id] = i
        if ev.split:
            prev = case_split.setdefault(ev.case_id, (ev.split, i))
            if prev[0] != ev.split:
                raise _err(path, i, "split",
                           f"case {ev.case_id!r} is in split {ev.split!r} here and in {prev[0]!r} on row {prev[1]}")
        events.append(ev)
    with_split = [e for e in events if e.split]
    if with_split and len(with_split) != len(events):
        row = next(i for (i, _), e in zip(rows, events) if not e.split)
        raise _err(path, row, "split", "some rows have a split and this one has none")
    if not with_split and not keep_splits:
        fr = split_fractions or {"train": 0.6, "val": 0.2, "test": 0.2}
        mapping = assign_splits([e.case_id for e in events], split_seed, fr)
        events = [replace(e, split=mapping[e.case_id]) for e in events]
    return training_only(events)


def training_only(events: list[Event]) -> list[Event]:
    """`events` less the concurrent events outside the train split (they are training data only:
    a held-out case contributes no frame of its actions)."""
    return [e for e in events if e.kind == "onset" or e.split in ("", "train")]


def write_manifest(events: list[Event], path: str | Path) -> None:
    """Write events as CSV with paths relative to the manifest's folder, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    base = path.parent.resolve()
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".manifest-", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=FIELDS, lineterminator="\n")
            w.writeheader()
            for e in events:
                row = asdict(e)
                row["video"] = os.path.relpath(e.video, base)
                row["track"] = os.path.relpath(e.track, base) if e.track else ""
                row["tips"] = os.path.relpath(e.tips, base) if e.tips else ""
                row["last_frame"] = "" if e.last_frame == e.onset_frame - 1 and e.kind == "onset" else e.last_frame
                row["kind"] = "" if e.kind == "onset" else e.kind
                row["keypoints"] = json.dumps([[round(x, 2), round(y, 2)] for x, y in e.keypoints])
                row["fps"] = f"{e.fps:g}"
                w.writerow(row)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise



def _event_array(event: Event, field_name: str, shape_tail: tuple, what: str):
    """The event's .npy file of `field_name`, or its array in a .npz (keyed by event id), as
    float64, checked against (n_frames, *shape_tail); None when the field is empty."""
    import numpy as np

    file = getattr(event, field_name)
    if not file:
        return None
    where = f"event {event.event_id!r}: {field_name} {file}"
    try:
        got = np.load(file, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise ManifestError(f"{where}: unreadable ({e})") from None
    if not isinstance(got, np.ndarray):  # an NpzFile
        with got:
            if event.event_id not in got.files:
                raise ManifestError(f"{where}: the archive holds no array named {event.event_id!r}")
            try:
                got = got[event.event_id]
            except (OSError, ValueError, EOFError) as e:
                raise ManifestError(f"{where}: array {event.event_id!r} unreadable ({e})") from None
    if got.ndim != 1 + len(shape_tail) or got.shape[1:] != shape_tail or not np.issubdtype(got.dtype, np.number):
        raise ManifestError(f"{where}: {got.dtype} {got.shape}, expected a numeric (n_frames, "
                            f"{', '.join(map(str, shape_tail))}) array of {what}")
    return got.astype(np.float64)


def load_track(event: Event):
    """The event's keypoint track, float64 (n_frames, 4, 2), rows all NaN on frames without an
    annotation; None when the event has none. A row partly NaN, or inf, is an error naming the frame."""
    import numpy as np

    track = _event_array(event, "track", (4, 2), "keypoints")
    if track is None:
        return None
    flat = track.reshape(len(track), -1)
    bad = np.flatnonzero(~(np.isfinite(flat).all(axis=1) | np.isnan(flat).all(axis=1)))
    if bad.size:
        raise ManifestError(f"event {event.event_id!r}: track {event.track}: non-finite keypoints at frame "
                            f"{int(bad[0])} ({bad.size} frames); a frame without an annotation has all its "
                            f"values NaN")
    return track


def labelled_frames(track) -> "np.ndarray":
    """Bool (n_frames,): the frames of a track (load_track) that hold an annotation."""
    import numpy as np

    return np.isfinite(track.reshape(len(track), -1)).all(axis=1)


def load_tips(event: Event):
    """The event's tip track, float32 (n_frames, 2) x, y px with NaN rows where the tip is unknown,
    or None when the event has none."""
    import numpy as np

    tips = _event_array(event, "tips", (2,), "tip positions")
    return None if tips is None else tips.astype(np.float32)
