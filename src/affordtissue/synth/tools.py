"""Laparoscopic instruments drawn in view pixels: a shaft from the frame border and a tip per type.

Each tool is drawn from its working point `tip` (the point that touches the tissue: the hook's
elbow, the jaws' tips, the blades' middle, the clip's middle) and its entry point `entry`
(outside the frame, where the shaft comes from). Local tip geometry is written in (a, b)
coordinates: a along the shaft towards the tissue, b across it, in units of `scale` px.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

SHAFT = (38, 38, 42)
SHAFT_HI = (120, 122, 128)
METAL = (168, 172, 178)
METAL_DARK = (88, 90, 96)
METAL_HI = (236, 238, 242)
CLIP = (214, 200, 150)          # a gold-anodised clip, visible against the steel jaws

# Length (in scale units) of each tip assembly behind the working point: where the shaft ends.
TIP_LENGTH = {"hook": 20.0, "grasper": 22.0, "scissors": 24.0, "clipper": 28.0}


def _frame(tip, entry):
    d = np.asarray(tip, np.float64) - np.asarray(entry, np.float64)
    u = d / max(np.linalg.norm(d), 1e-6)
    return u, np.array([-u[1], u[0]])


def _jaw(a0, b0, ang, length, w0, w1, curve=0.0, k=10):
    """Outline (in a, b units) of a tapered, optionally curved jaw from (a0, b0) at angle ang."""
    s = np.linspace(0, 1, k)
    ca, sa = np.cos(ang), np.sin(ang)
    # centreline along the jaw direction with a sideways bow `curve` (fraction of length)
    ca_ = a0 + s * length * ca - curve * length * s**2 * sa
    cb_ = b0 + s * length * sa + curve * length * s**2 * ca
    w = w0 + (w1 - w0) * s
    na, nb = -sa, ca
    left = np.stack([ca_ + na * w, cb_ + nb * w], 1)
    right = np.stack([ca_ - na * w, cb_ - nb * w], 1)
    return np.concatenate([left, right[::-1]])


@functools.lru_cache(maxsize=4096)
def _tip_geometry(kind: str, opening_q: int) -> tuple:
    """Local tip drawing ops for an opening quantised to 1/50: ((op, colour, pts (k, 2), width), ...).

    op is "poly" (filled), "line" (open polyline). Points are in (a, b) scale units.
    """
    opening = opening_q / 50.0
    ring = -TIP_LENGTH[kind]
    ops = [("poly", METAL_DARK, [[ring, -5.2], [ring + 2.2, -4.8], [ring + 2.2, 4.8], [ring, 5.2]], 0)]
    if kind == "hook":
        # Insulated neck, bare steel rod, and the L-shaped hook bent sideways at the elbow (tip).
        ops += [("poly", SHAFT, [[ring + 2, -2.6], [-9, -1.6], [-9, 1.6], [ring + 2, 2.6]], 0),
                ("poly", METAL, [[-9, -1.2], [0.8, -1.0], [0.8, 1.0], [-9, 1.2]], 0),
                ("poly", METAL, [[-1.2, -0.3], [0.9, -0.4], [0.2, 7.0], [-2.0, 6.8]], 0),
                ("line", METAL_HI, [[-8, -0.5], [0, -0.5]], 0.5),
                ("line", METAL_DARK, [[-0.3, 0.4], [-0.9, 6.2]], 0.5)]
    elif kind == "grasper":
        half = np.deg2rad(4 + 26 * opening)
        length = 16.0
        pivot = -length * np.cos(half) - 1
        ops.append(("poly", METAL_DARK, [[ring + 2, -4.2], [pivot + 1, -3.2], [pivot + 1, 3.2], [ring + 2, 4.2]], 0))
        for sgn in (-1, 1):
            ops.append(("poly", METAL, _jaw(pivot, sgn * 1.2, sgn * half, length, 2.6, 1.3), 0))
            # serrated inner edge: one zigzag polyline
            s_ = np.linspace(0.15, 0.95, 13)
            pa = pivot + s_ * length * np.cos(half)
            pb = sgn * (1.2 + s_ * length * np.sin(half)) - sgn * np.tile([0.0, 1.0], 7)[:13] * 1.1
            ops.append(("line", METAL_DARK, np.stack([pa, pb], 1), 0.3))
            ops.append(("line", METAL_HI, [[pivot + 2, sgn * 2.4],
                                           [pivot + length * 0.9 * np.cos(half), sgn * (2.4 + length * 0.9 * np.sin(half))]], 0.4))
    elif kind == "scissors":
        half = np.deg2rad(3 + 20 * opening)
        length = 18.0
        pivot = -13.0
        ops += [("poly", SHAFT, [[ring + 2, -4.0], [pivot + 1, -2.8], [pivot + 1, 2.8], [ring + 2, 4.0]], 0),
                ("poly", METAL_DARK, [[pivot - 1, -2.8], [pivot + 2, -2.2], [pivot + 2, 2.2], [pivot - 1, 2.8]], 0)]
        for sgn in (-1, 1):  # Metzenbaum blades curved to the same side
            ops.append(("poly", METAL if sgn > 0 else METAL_DARK,
                        _jaw(pivot + 1, sgn * 0.6, sgn * half, length, 2.0, 0.4, curve=0.22), 0))
        ops.append(("poly", METAL_HI, _jaw(pivot + 1, 0.6, half, length, 0.5, 0.1, curve=0.22), 0))
    elif kind == "clipper":
        half = np.deg2rad(2 + 9 * opening)
        length = 20.0
        pivot = -13.0
        ops.append(("poly", METAL_DARK, [[ring + 2, -4.6], [pivot + 1, -3.8], [pivot + 1, 3.8], [ring + 2, 4.6]], 0))
        for sgn in (-1, 1):
            ops.append(("poly", METAL, _jaw(pivot, sgn * 1.6, sgn * half, length, 2.2, 1.6), 0))
        # The clip between the jaws: two legs joined at the back (a narrow V).
        leg = 1.0 + 7.0 * np.sin(half)
        ops += [("poly", CLIP, [[pivot + 3, -1.2], [pivot + 18, -leg], [pivot + 18, -leg + 1.1], [pivot + 4.2, -0.2],
                                [pivot + 4.2, 0.2], [pivot + 18, leg - 1.1], [pivot + 18, leg], [pivot + 3, 1.2]], 0),
                ("line", METAL_HI, [[pivot + 4, -0.9], [pivot + 17, -leg + 0.4]], 0.3)]
    else:
        raise ValueError(f"unknown tool {kind!r}")
    return tuple((op, col, np.asarray(pts, np.float64), w) for op, col, pts, w in ops)


@functools.lru_cache(maxsize=4096)
def _packed(kind: str, opening_q: int):
    """_tip_geometry as one (K, 2) point array, with per-op (op, colour, start, stop, width)."""
    ops = _tip_geometry(kind, opening_q)
    pts = np.concatenate([g[2] for g in ops])
    ends = np.cumsum([len(g[2]) for g in ops])
    return pts, tuple((g[0], g[1], int(e - len(g[2])), int(e), g[3]) for g, e in zip(ops, ends))


# Shaft outline and stripe in (across-fraction, is-back) form: x = front/back + v * frac * width.
_SHAFT = np.array([[1, 0], [1, 1], [-1, 1], [-1, 0], [0.55, 0], [0.55, 1], [0.2, 1], [0.2, 0], [0.4, 0], [0.4, 1]])


def draw_tool(img: np.ndarray, kind: str, tip, entry, opening: float, scale: float) -> None:
    """Draw one instrument in place on an RGB uint8 image (view px)."""
    tip = np.asarray(tip, np.float64)
    back = np.asarray(entry, np.float64)
    u, v = _frame(tip, back)
    k = float(scale)
    front = tip - u * TIP_LENGTH[kind] * k
    h, w = img.shape[:2]
    # Nothing to draw when the whole shaft lies outside the frame (retracted, not yet entered).
    probe = front + np.linspace(-0.1, 1.0, 12)[:, None] * (back - front)
    pad = 16 * k
    if not ((probe[:, 0] > -pad) & (probe[:, 0] < w + pad) & (probe[:, 1] > -pad) & (probe[:, 1] < h + pad)).any():
        return
    pts, ops = _packed(kind, int(round(float(np.clip(opening, 0, 1)) * 50)))
    # Shaft: tapers towards the tip (perspective), a highlight stripe along one side.
    w_f, w_b = 5.4 * k, 15.0 * k
    base = np.where(_SHAFT[:, 1:] > 0, back, front)
    shaft = base + v * (_SHAFT[:, :1] * np.where(_SHAFT[:, 1:] > 0, w_b, w_f))
    A = np.stack([u, v]) * k          # (a, b) -> view: [a b] @ A + tip
    q = np.round(np.concatenate([shaft, pts @ A + tip]) * 16).astype(np.int32)
    cv2.fillPoly(img, [q[0:4]], SHAFT, cv2.LINE_AA, shift=4)
    cv2.fillPoly(img, [q[4:8]], SHAFT_HI, cv2.LINE_AA, shift=4)
    cv2.polylines(img, [q[8:10]], False, METAL_HI, max(int(round(k * 0.8)), 1), cv2.LINE_AA, shift=4)
    for op, col, i0, i1, lw in ops:
        if op == "poly":
            cv2.fillPoly(img, [q[10 + i0:10 + i1]], col, cv2.LINE_AA, shift=4)
        else:
            cv2.polylines(img, [q[10 + i0:10 + i1]], False, col, max(int(round(lw * k)), 1), cv2.LINE_AA, shift=4)


def tool_mask(kind, tip, entry, opening, scale, height, width) -> np.ndarray:
    """(H, W) bool mask of the pixels the tool covers."""
    m = np.zeros((height, width, 3), np.uint8)
    draw_tool(m, kind, tip, entry, opening, scale)
    return m.max(axis=2) > 0
