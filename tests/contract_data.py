"""A small dataset in the AffordTissue annotation contract, written by the tests.

Two sources at two frame sizes and rates: `cholec80` clips as mp4 (128x96, 25 fps) and `heichole`
clips as folders of frame_00001.png ... (160x120, 10 fps). Each clip shows a bright disc (the
target) on a textured background and a dark tool tip that closes in on it; its JSON has the
contact points of a square around the disc on every frame of the affordance range (or on one
frame only, `one_frame=True`) and the tool tip on every frame. Paths in the index are absolute
paths of an imaginary authors' machine (AUTHORS), as in the paper's index; the importer re-roots
them under the data root.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

AUTHORS = "/mnt/disk1/authors/surg_act"
COLUMNS = ("case_dir", "clip_stem", "json_path", "mp4_path", "frames_dir", "start_frame", "end_frame",
           "video_num_frames", "video_fps", "video_duration_ms", "clip_num_frames", "split_name")


@dataclass
class Clip:
    case: str
    stem: str
    tool: str = "Hook"
    action: str = "  Dissecting "
    split: str = "train"
    start: int = 1000        # source frame of the clip's first frame
    n: int = 30              # clip frames
    aff: tuple = (4, 24)     # affordance range, clip-relative
    act: int = 26            # action start, clip-relative
    one_frame: bool = False  # contact points on one frame of the range only

    @property
    def source(self) -> str:
        return self.case.rsplit("_", 1)[0]

    @property
    def frames(self) -> bool:
        return self.source == "heichole"

    @property
    def size(self) -> tuple:
        return (120, 160) if self.frames else (96, 128)

    @property
    def fps(self) -> float:
        return 10.0 if self.frames else 25.0


def default_clips() -> list[Clip]:
    """Six cases (two per split), both sources in every split, the four pairs of the contract's
    strings, one clip annotated on one frame only."""
    return [
        Clip("cholec80_1", "1000_1029", split="train"),
        Clip("cholec80_1", "2000_2029", tool="grasper", action="grasping", start=2000, split="train"),
        Clip("heichole_1", "0500_0529", tool="Clipper", action="clip", start=500, split="train", one_frame=True),
        Clip("cholec80_2", "1000_1029", tool="scissors", action="Cutting", split="train"),
        Clip("heichole_2", "0100_0129", start=100, split="val"),
        Clip("cholec80_3", "3000_3029", tool="grasper", action="grasp", start=3000, split="val"),
        Clip("cholec80_4", "1000_1029", split="test"),
        Clip("heichole_3", "0700_0729", tool="grasper", action="Grasping", start=700, split="test"),
    ]


def target_centre(c: Clip, t: int) -> tuple[float, float]:
    """The disc's centre at clip frame t (it drifts slowly: a moving camera)."""
    h, w = c.size
    return (0.55 * w + 0.1 * w * np.sin(t / 9.0), 0.5 * h + 0.08 * h * np.cos(t / 7.0))


def tip_at(c: Clip, t: int) -> tuple[float, float]:
    """The tool tip at clip frame t: from the top-left corner to the target at the action start."""
    h, w = c.size
    cx, cy = target_centre(c, t)
    a = min(1.0, t / max(c.act, 1))
    return (float(0.1 * w + a * (cx - 0.1 * w)), float(0.15 * h + a * (cy - 0.15 * h)))


def render(c: Clip, t: int) -> np.ndarray:
    """RGB frame t of the clip."""
    h, w = c.size
    rng = np.random.default_rng([t, len(c.case)])
    img = np.full((h, w, 3), (150, 60, 50), np.uint8)
    img = np.clip(img.astype(np.int16) + rng.integers(-12, 12, img.shape), 0, 255).astype(np.uint8)
    cx, cy = target_centre(c, t)
    cv2.circle(img, (int(cx), int(cy)), max(4, w // 14), (240, 200, 120), -1, cv2.LINE_AA)
    tx, ty = tip_at(c, t)
    cv2.line(img, (0, 0), (int(tx), int(ty)), (30, 30, 30), 3, cv2.LINE_AA)
    return img


def annotation(c: Clip) -> dict:
    h, w = c.size
    r = w / 14
    a0, a1 = c.aff
    labelled = [a1 - 3] if c.one_frame else range(a0, a1 + 1)
    points = []
    for t in labelled:
        cx, cy = target_centre(c, t)
        points += [{"frameIndex": c.start + t, "type": "contact", "x": round(x, 3), "y": round(y, 3)}
                   for x, y in ((cx - r, cy - r), (cx + r, cy - r), (cx + r, cy + r), (cx - r, cy + r))]
    for t in range(c.n):
        x, y = tip_at(c, t)
        points.append({"frameIndex": c.start + t, "type": "tool_tip", "x": round(x, 3), "y": round(y, 3)})
        points.append({"frameIndex": c.start + t, "type": "tool_anchor", "x": 0.0, "y": 0.0})
    return {"tool": c.tool, "action": c.action, "affordance_range": {"start": c.start + a0, "end": c.start + a1},
            "action_range": {"start": c.start + c.act, "end": c.start + c.n - 1}, "points": points}


def write_contract(root: Path, clips: list[Clip] | None = None) -> Path:
    """Write the dataset under `root` (the data root) and its index CSV at root/index.csv, with
    the authors' absolute paths; returns the index."""
    root = Path(root)
    clips = default_clips() if clips is None else clips
    rows = []
    for c in clips:
        (root / "raw" / c.case / "annotation").mkdir(parents=True, exist_ok=True)
        (root / "raw" / c.case / "annotation" / f"clip_{c.stem}.json").write_text(json.dumps(annotation(c)))
        frames_dir = mp4 = ""
        if c.frames:
            folder = root / "images" / f"{c.case}_{c.stem}"
            folder.mkdir(parents=True, exist_ok=True)
            for t in range(c.n):
                cv2.imwrite(str(folder / f"frame_{t + 1:05d}.png"), cv2.cvtColor(render(c, t), cv2.COLOR_RGB2BGR))
            frames_dir = f"{AUTHORS}/images/{c.case}_{c.stem}"
        else:
            (root / "raw" / c.case / "clips").mkdir(parents=True, exist_ok=True)
            path = root / "raw" / c.case / "clips" / f"clip_{c.stem}.mp4"
            h, w = c.size
            vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), c.fps, (w, h))
            for t in range(c.n):
                vw.write(cv2.cvtColor(render(c, t), cv2.COLOR_RGB2BGR))
            vw.release()
            mp4 = f"{AUTHORS}/raw/{c.case}/clips/clip_{c.stem}.mp4"
        rows.append({"case_dir": c.case, "clip_stem": c.stem,
                     "json_path": f"{AUTHORS}/raw/{c.case}/annotation/clip_{c.stem}.json", "mp4_path": mp4,
                     "frames_dir": frames_dir, "start_frame": c.start, "end_frame": c.start + c.n - 1,
                     "video_num_frames": c.n, "video_fps": c.fps, "video_duration_ms": int(c.n * 1000 / c.fps),
                     "clip_num_frames": c.n, "split_name": c.split})
    index = root / "index.csv"
    write_index(index, rows)
    return index


def write_index(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else list(COLUMNS), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def read_index(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))
