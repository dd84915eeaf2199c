"""Seeded, recorded augmented views of a training clip (docs/design.md 3: cached augmented views).

One view = one affine transform in original-frame pixels (horizontal flip, scale, rotation,
translation about the frame centre) applied to every context frame and to the target polygon,
then a brightness/contrast jitter shared by the clip.

The affine is defined, recorded and applied to the polygon in original-frame pixels. The frames
are warped after `io.video.preprocess_frames` has area-resized them to the encoder input, with
the same map expressed in that grid (S M S^-1, S the resize scaling): geometrically identical,
and it reuses the resized frames of view 0 instead of warping and area-resizing full frames
again (3-10x the cost of decoding them). Resampling differs from warp-then-resize only by
bilinear interpolation on the already anti-aliased small frame. Each view's RNG is derived from
(augment.seed, event_id, t0, view) alone, so a view does not depend on processing order
(unlike a random flip frozen into a cache by a loop counter, cf. fast-DiT), and its record
(JSON in the store's `aug` column) says exactly what was done.

Coordinates: continuous pixels, x right, y down, pixel centres at +0.5 (as `targets`).
"""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np

# Resample a view whose transformed target centroid leaves the frame (keeps targets on screen).
MAX_TRIES = 20


def view_rng(seed: int, event_id: str, t0: int, view: int) -> np.random.Generator:
    """The RNG of one augmented view, a function of its identity only."""
    h = int.from_bytes(hashlib.sha256(str(event_id).encode()).digest()[:8], "little")
    return np.random.default_rng([int(seed), h, int(t0), int(view)])


def affine_matrix(height: int, width: int, hflip: bool, scale: float, rotate_deg: float,
                  tx: float, ty: float) -> np.ndarray:
    """(2, 3) map p' = c + t + s R F (p - c) in continuous pixels; c the frame centre.

    F mirrors x when `hflip`; R rotates by `rotate_deg` (positive: clockwise on screen, since y
    points down); t = (tx, ty) in pixels.
    """
    c = np.array([width / 2.0, height / 2.0])
    th = np.deg2rad(rotate_deg)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    flip = np.diag([-1.0 if hflip else 1.0, 1.0])
    a = scale * rot @ flip
    b = c + np.array([tx, ty]) - a @ c
    return np.hstack([a, b[:, None]])


def transform_points(matrix: np.ndarray, pts) -> np.ndarray:
    """Apply a (2, 3) affine to (N, 2) points."""
    p = np.asarray(pts, np.float64)
    return p @ matrix[:, :2].T + matrix[:, 2]


def warp_frames(frames: np.ndarray, matrix: np.ndarray, frame_size: tuple | None = None) -> np.ndarray:
    """Warp (T, h, w, 3) frames by an affine in continuous pixels of a `frame_size` (H, W) frame.

    `frame_size` None means the frames are at that size; otherwise the map is rescaled to the
    frames' own grid. Borders reflect (cv2.BORDER_REFLECT_101), bilinear interpolation.
    """
    h, w = frames.shape[1:3]
    m = np.asarray(matrix, np.float64)
    if frame_size is not None and tuple(frame_size) != (h, w):
        s = np.diag([w / frame_size[1], h / frame_size[0], 1.0])
        m = (s @ np.vstack([m, [0, 0, 1]]) @ np.linalg.inv(s))[:2]
    # cv2 puts pixel centres at integers: shift the map into that convention.
    m = m.copy()
    m[:, 2] += m[:, :2] @ np.array([0.5, 0.5]) - 0.5
    return np.stack([
        cv2.warpAffine(f, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
        for f in frames
    ])


def jitter_photometric(frames: np.ndarray, brightness: float, contrast: float) -> np.ndarray:
    """Contrast about the clip's mean level, then a brightness shift (fraction of 255); uint8."""
    mean = float(frames.mean())
    lut = (np.arange(256, dtype=np.float64) - mean) * contrast + mean + 255.0 * brightness
    lut = np.clip(np.rint(lut), 0, 255).astype(np.uint8)
    return np.stack([cv2.LUT(f, lut) for f in frames])


def sample_view(rng: np.random.Generator, height: int, width: int, centroid, *, hflip: float,
                scale: tuple, rotate_deg: float, translate: float, brightness: float,
                contrast: float) -> dict:
    """Draw one view's parameters; the record (JSON-able) includes the (2, 3) matrix."""
    for tries in range(1, MAX_TRIES + 1):
        flip = bool(rng.random() < hflip)
        s = float(rng.uniform(scale[0], scale[1]))
        r = float(rng.uniform(-rotate_deg, rotate_deg))
        tx = float(rng.uniform(-translate, translate) * width)
        ty = float(rng.uniform(-translate, translate) * height)
        b = float(rng.uniform(-brightness, brightness))
        c = float(rng.uniform(1.0 - contrast, 1.0 + contrast))
        m = affine_matrix(height, width, flip, s, r, tx, ty)
        cx, cy = transform_points(m, [centroid])[0]
        if 0.0 <= cx <= width and 0.0 <= cy <= height:
            break
    return {
        "transform": "affine+photometric",
        "hflip": flip, "scale": s, "rotate_deg": r, "translate_px": [tx, ty],
        "brightness": b, "contrast": c, "tries": tries,
        "matrix": m.tolist(), "coords": "continuous pixels of the original frame, centres at +0.5",
        "border": "reflect101", "interp": "linear", "warped_at": "clip.px (S M S^-1)",
    }


def apply_view(frames: np.ndarray, polygon, record: dict, frame_size: tuple | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Apply a view record to (T, h, w, 3) uint8 frames and an (N, 2) original-pixel polygon.

    `frame_size` (H, W): the original frame the record's matrix lives in, when the frames are
    already resized (see the module docstring); None when they are the original frames.
    """
    m = np.asarray(record["matrix"], np.float64)
    out = warp_frames(frames, m, frame_size)
    out = jitter_photometric(out, record["brightness"], record["contrast"])
    return out, transform_points(m, polygon)


def record_json(record: dict) -> str:
    return json.dumps(record, sort_keys=True)
