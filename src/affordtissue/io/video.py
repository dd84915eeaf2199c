"""Frame sources (a video file or a folder of frames) and the one resize every model input uses.

`FrameSource.open(path)` gives the same interface for both: `read(indices)` returns RGB uint8
frames by index, decoding a video file in one forward pass (`grab()` past unneeded frames,
`retrieve()` only the needed ones). Indices before the first available frame repeat the first
frame (docs/design.md 3, sampling). The container's frame count is never trusted: a video ends where
decoding ends, and asking past that end is an error naming the file and the last frame decoded;
`end_index()` gives the last real frame (for a video file, by decoding on to its end once).

Frame folders named by frame number may have gaps (CholecT50 keeps only its labelled 1 fps
frames). `missing_frames` decides what a gap means: "error" (the default) refuses the folder,
naming the first missing frame; "hold" lets the last earlier frame on disk stand in for each
missing one. `held(indices)` counts the stand-ins among a list of indices and `last_held` those
of the last `read()`, so callers can record how much of a clip was held over.

`preprocess_frames` is the single resize from source frames to the encoder input; the decode
stage and the live predictor both call it so cached and live inputs are the same pixels.
"""

from __future__ import annotations

import bisect
import logging
import os
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np

log = logging.getLogger(__name__)

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
# Relative fps disagreement tolerated between a container and the manifest (29.97 vs 30 passes).
FPS_TOLERANCE = 0.01
# What a missing frame of a numbered frame folder means (decode.missing_frames).
MISSING_FRAMES = ("error", "hold")


class VideoReadError(RuntimeError):
    """A video file or frame folder is unreadable, truncated, or disagrees with the manifest."""


def _check_policy(missing_frames: str) -> None:
    if missing_frames not in MISSING_FRAMES:
        raise ValueError(f"missing_frames = {missing_frames!r}; choose one of {list(MISSING_FRAMES)}")


def scan_frame_folder(folder: str | Path, missing_frames: str = "error") -> tuple[list[int], list[Path]]:
    """(frame indices, image files) of a frame folder in frame order.

    Integer stems are frame indices (`000612.png` is frame 612); a gap in them is an error
    naming the first missing frame unless `missing_frames` is "hold". Otherwise frames are
    numbered by sorted name from 0.
    """
    _check_policy(missing_frames)
    folder = Path(folder)
    files = [Path(e.path) for e in os.scandir(folder)
             if e.is_file() and not e.name.startswith(".") and e.name.lower().endswith(IMAGE_EXTS)]
    if not files:
        raise VideoReadError(f"{folder}: frame folder holds no images ({', '.join(IMAGE_EXTS)})")
    stems = [f.stem for f in files]
    if not all(s.isdigit() for s in stems):
        files = sorted(files, key=lambda f: f.name)
        return list(range(len(files))), files
    numbered = sorted(zip((int(s) for s in stems), files))
    idx = [i for i, _ in numbered]
    for (a, fa), (b, fb) in zip(numbered, numbered[1:]):
        if a == b:
            raise VideoReadError(f"{folder}: frame {a} appears twice ({fa.name}, {fb.name})")
        if b != a + 1 and missing_frames == "error":
            raise VideoReadError(
                f"{folder}: frame {a + 1} is missing (frames are numbered {idx[0]}..{idx[-1]}; "
                f"{b - a - 1} missing after {fa.name}; decode.missing_frames: hold lets the last "
                f"earlier frame stand in)"
            )
    return idx, [f for _, f in numbered]


def links_outside(folder: str | Path, root: str | Path) -> list[tuple[Path, Path]]:
    """(entry, where it resolves) of every symbolic link in a frame folder that resolves outside
    `root` (a frame DVC, hashing the folder under root, would not see change); [] for a video file."""
    folder, root = Path(folder), Path(root).resolve()
    if not folder.is_dir():
        return []
    out = []
    for e in os.scandir(folder):
        if e.is_symlink():
            target = Path(e.path).resolve()
            if not target.is_relative_to(root):
                out.append((Path(e.path), target))
    return sorted(out)


def first_index(path: str | Path, missing_frames: str = "error") -> int:
    """Index of the first available frame: 0 for a video file, the first stem for a folder."""
    path = Path(path)
    return scan_frame_folder(path, missing_frames)[0][0] if path.is_dir() else 0


def _check_size(path, size, expected_size):
    if expected_size is not None and tuple(size) != tuple(expected_size):
        raise VideoReadError(
            f"{path}: frame size {size[1]}x{size[0]} (WxH) disagrees with the manifest's "
            f"{expected_size[1]}x{expected_size[0]}"
        )


class FrameSource:
    """RGB uint8 frames by index from a video file or a frame folder. Use `FrameSource.open`."""

    path: Path
    fps: float | None      # None for a frame folder (the manifest's fps is taken as given)
    size: tuple            # (height, width)
    first_index: int
    last_index: int | None  # None for a video file until decoding reaches its end
    missing_frames: str = "error"
    missing: int = 0        # frames missing between first_index and last_index (held over)
    last_held: int = 0      # held-over stand-ins among the indices of the last read()

    @classmethod
    def open(cls, path: str | Path, expected_fps: float | None = None,
             expected_size: tuple | None = None, missing_frames: str = "error") -> "FrameSource":
        """Open and validate a source; `expected_size` is (height, width) as in the manifest.

        `missing_frames` ("error" | "hold") is the policy for gaps in a numbered frame folder.
        """
        path = Path(path)
        _check_policy(missing_frames)
        if path.is_dir():
            return _FolderSource(path, expected_size, missing_frames)
        return _VideoFileSource(path, expected_fps, expected_size)

    def iter_frames(self, indices: Iterable[int]) -> Iterator[tuple[int, np.ndarray]]:
        """(index, frame) for the distinct requested indices in increasing order."""
        raise NotImplementedError

    def read(self, indices: Iterable[int]) -> dict[int, np.ndarray]:
        """{index: (H, W, 3) RGB uint8} for every requested index (before-start ones padded,
        missing ones held over; `last_held` then counts the held ones)."""
        indices = [int(i) for i in indices]
        got = dict(self.iter_frames(indices))
        self.last_held = self.held(indices)
        return {i: got[max(i, self.first_index)] for i in indices}

    def source_index(self, i: int) -> int:
        """The frame on disk that stands for index i: the first frame for indices before it,
        the last earlier frame on disk for a missing one, else i itself."""
        return max(int(i), self.first_index)

    def held(self, indices: Iterable[int]) -> int:
        """How many of `indices` (counted with repeats) are missing frames a held-over earlier
        frame stands in for; start padding is not holding. 0 for a video file."""
        return 0

    def end_index(self) -> int:
        """Index of the last real frame (a video file is decoded on to its end, once)."""
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _FolderSource(FrameSource):
    def __init__(self, path: Path, expected_size, missing_frames: str = "error"):
        self.path = path
        self.missing_frames = missing_frames
        self.indices, self.files = scan_frame_folder(path, missing_frames)
        self._on_disk = set(self.indices)
        self.first_index, self.last_index = self.indices[0], self.indices[-1]
        self.missing = self.last_index - self.first_index + 1 - len(self.files)
        self.fps = None
        first = self._imread(self.files[0])
        self.size = first.shape[:2]
        _check_size(self.files[0], self.size, expected_size)

    def _imread(self, f: Path) -> np.ndarray:
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise VideoReadError(f"{f}: unreadable image in frame folder {self.path}")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def _position(self, i: int) -> int:
        """Position in self.files of the frame standing for index i (i >= first_index)."""
        if i > self.last_index:
            raise VideoReadError(
                f"{self.path}: frame {i} requested but the folder ends at frame {self.last_index} "
                f"({self.files[-1].name})"
            )
        if not self.missing:
            return i - self.first_index
        return bisect.bisect_right(self.indices, i) - 1

    def source_index(self, i: int) -> int:
        return self.indices[self._position(max(int(i), self.first_index))]

    def held(self, indices) -> int:
        if not self.missing:
            return 0
        return sum(1 for i in indices
                   if int(i) > self.first_index and int(i) <= self.last_index and int(i) not in self._on_disk)

    def end_index(self) -> int:
        return self.last_index

    def iter_frames(self, indices):
        prev_pos, img = None, None
        for i in sorted({max(int(i), self.first_index) for i in indices}):
            pos = self._position(i)
            if pos != prev_pos:  # a run of missing frames reads its stand-in once
                img = self._imread(self.files[pos])
                if img.shape[:2] != self.size:
                    raise VideoReadError(
                        f"{self.files[pos]}: frame size {img.shape[1]}x{img.shape[0]} "
                        f"differs from the folder's first frame {self.size[1]}x{self.size[0]}"
                    )
                prev_pos = pos
            yield i, img


class _VideoFileSource(FrameSource):
    def __init__(self, path: Path, expected_fps, expected_size):
        self.path = path
        self.first_index = 0
        self.last_index = None
        self._open()
        self.fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.size = self._first.shape[:2]
        if expected_fps is not None and self.fps <= 0:
            log.warning("%s: container reports no frame rate; taking the manifest's %g fps", path, expected_fps)
        elif expected_fps is not None and abs(self.fps - expected_fps) > FPS_TOLERANCE * expected_fps:
            self.close()
            raise VideoReadError(f"{path}: video runs at {self.fps:g} fps but the manifest says {expected_fps:g}")
        try:
            _check_size(path, self.size, expected_size)
        except VideoReadError:
            self.close()
            raise

    def _open(self):
        if not self.path.is_file():
            raise VideoReadError(f"{self.path}: video file not found")
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise VideoReadError(f"{self.path}: cannot open video (unreadable or not a video)")
        # Decode frame 0 now: an empty or undecodable stream fails here, not mid-run.
        ok = cap.grab()
        frame = cap.retrieve()[1] if ok else None
        if frame is None:
            cap.release()
            raise VideoReadError(f"{self.path}: video has no decodable frames")
        self._cap = cap
        self._first = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        self._pos = 1  # index of the frame the next grab() decodes

    def iter_frames(self, indices):
        wanted = sorted({max(int(i), 0) for i in indices})
        if not wanted:
            return
        later = [i for i in wanted if i > 0]
        if later and later[0] < self._pos:
            # A backwards request: container seeking is not frame-exact, so decode again from 0.
            self.close()
            self._open()
        for i in wanted:
            if i == 0:
                yield 0, self._first
                continue
            while self._pos < i:
                if not self._cap.grab():
                    self._truncated(i)
                self._pos += 1
            ok = self._cap.grab()
            frame = self._cap.retrieve()[1] if ok else None
            if frame is None:
                self._truncated(i)
            self._pos += 1
            if frame.shape[:2] != self.size:
                raise VideoReadError(f"{self.path}: frame {i} has size {frame.shape[1]}x{frame.shape[0]}, "
                                     f"frame 0 had {self.size[1]}x{self.size[0]}")
            yield i, cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)

    def end_index(self) -> int:
        if self.last_index is None:
            if self._cap is None:
                self._open()
            while self._cap.grab():  # on from where reading stopped; no pixels are converted
                self._pos += 1
            self.last_index = self._pos - 1
        return self.last_index

    def _truncated(self, i):
        self.last_index = self._pos - 1
        raise VideoReadError(
            f"{self.path}: frame {i} requested but decoding ended after frame {self.last_index} "
            f"(truncated video, or the manifest asks for frames past its end)"
        )

    def close(self):
        cap = getattr(self, "_cap", None)
        if cap is not None:
            cap.release()
            self._cap = None


def preprocess_frames(frames: np.ndarray, size: tuple) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, h, w, 3) uint8 with cv2.INTER_AREA; `size` is (h, w).

    The one resize from source frames to encoder input, shared by decode and the live predictor.
    """
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"expected (T, H, W, 3) uint8 frames, got {frames.shape} {frames.dtype}")
    h, w = int(size[0]), int(size[1])
    if frames.shape[1:3] == (h, w):
        return frames.copy()
    out = np.empty((frames.shape[0], h, w, 3), np.uint8)
    for i, f in enumerate(frames):
        out[i] = cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA)
    return out
