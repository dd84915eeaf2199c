"""One synthetic patient: the hepatocystic anatomy laid out in a world larger than the view.

World coordinates are units of a `WORLD_W` x `WORLD_H` plane, y down (the texture has `scale`
px per unit; 0.75 at the default frame size, see render.world_scale). The layout follows the
critical-view-of-safety exposure of a laparoscopic cholecystectomy: liver above, the gallbladder
retracted with its fundus up and to the right, the infundibulum and neck down and to the left,
the cystic duct running from the neck to the common bile duct, the cystic artery above it in
Calot's triangle (bounded by the duct, the bile duct and the liver edge) under a pad of fat, and
adhesion bands from the gallbladder's free side to the omentum below.

`make_anatomy` draws the layout from a Generator; `render_world` paints it once per case into an
RGB texture plus a specular (wetness) layer; `sample_target` picks an event's target quadrilateral.

Why one module: the layout, its texture and the targets draw from one Generator in a fixed
order, on which every benchmark byte depends; one file keeps that order visible.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

WORLD_W, WORLD_H = 1408, 1024

# Target quadrilateral half-sizes in world units (along, across) per site; small on purpose (the
# paper's keypoints mark a small tissue region).
_QUAD_FRONT = (14.0, 8.0)
_QUAD_FAT = (12.0, 10.0)
_QUAD_GB = (14.0, 11.0)
# Share of grasper-grasp targets on the fundus (the rest: Hartmann's pouch, beside Calot's fat,
# where grasper-dissect works, so that the action decides between the two in one view).
GRASP_FUNDUS = 0.25


def _resample(pts: np.ndarray, k: int) -> np.ndarray:
    """(k, 2) points evenly spaced by arclength along the polyline `pts` (N, 2)."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], k)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def bezier(p0, p1, p2, k: int = 64) -> np.ndarray:
    """(k, 2) arclength-uniform samples of the quadratic Bezier p0 -> p2 with control p1."""
    t = np.linspace(0.0, 1.0, 4 * k)[:, None]
    p0, p1, p2 = (np.asarray(p, np.float64) for p in (p0, p1, p2))
    return _resample((1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2, k)


@dataclass(frozen=True)
class Tube:
    """A curved tubular structure: centreline (K, 2) evenly spaced, half-width (K,) in world units."""

    center: np.ndarray
    halfwidth: np.ndarray

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.center, axis=0), axis=1).sum())

    def tangents(self) -> np.ndarray:
        d = np.gradient(self.center, axis=0)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def normals(self) -> np.ndarray:
        t = self.tangents()
        return np.stack([-t[:, 1], t[:, 0]], axis=1)

    def at(self, u: float):
        """(point, unit tangent, unit normal, half-width) at arclength fraction u in [0, 1]."""
        k = len(self.center) - 1
        x = float(np.clip(u, 0.0, 1.0)) * k
        i = min(int(x), k - 1)
        f = x - i
        p = self.center[i] * (1 - f) + self.center[i + 1] * f
        t = self.center[i + 1] - self.center[i]
        t = t / np.linalg.norm(t)
        hw = float(self.halfwidth[i] * (1 - f) + self.halfwidth[i + 1] * f)
        return p, t, np.array([-t[1], t[0]]), hw

    def outline(self) -> np.ndarray:
        """Closed polygon (2K, 2) around the tube."""
        n = self.normals() * self.halfwidth[:, None]
        return np.concatenate([self.center + n, (self.center - n)[::-1]])


@dataclass(frozen=True)
class Anatomy:
    """The layout of one synthetic patient (all coordinates in world units)."""

    gb: Tube                  # gallbladder centreline, neck (u=0) -> fundus (u=1)
    gb_outline: np.ndarray    # closed polygon, fundus capped
    liver_sign: float         # gb.normals() * liver_sign points to the liver bed side
    liver_edge: np.ndarray    # (WORLD_W,) y of the liver's free edge per x: liver is above
    cbd: Tube                 # common bile duct
    duct: Tube                # cystic duct, neck (v=0) -> junction with the bile duct (v=1)
    artery: Tube              # cystic artery, gallbladder (v=0) -> hepatic side (v=1)
    calot: np.ndarray         # (3, 2) Calot's triangle: neck, duct junction, liver edge
    fat: tuple                # Calot's-triangle fat lobules: ((cx, cy, ax, ay, angle_deg), ...)
    bands: tuple              # adhesion bands (Tube, ...), gallbladder end at v=0; [0] leaves Hartmann's pouch
    palette: dict = field(default_factory=dict)

    def front(self, u: float):
        """(point, tangent, outward normal) on the gallbladder-liver dissection front at u."""
        p, t, n, hw = self.gb.at(u)
        n = n * self.liver_sign
        return p + n * hw, t, n


def make_anatomy(rng: np.random.Generator) -> Anatomy:
    """Draw one patient's layout; every number comes from `rng`."""
    W, H = WORLD_W, WORLD_H
    phi = np.deg2rad(rng.uniform(-48.0, -18.0))
    axis = np.array([np.cos(phi), np.sin(phi)])
    perp = np.array([-axis[1], axis[0]])
    length = rng.uniform(330.0, 430.0)
    wmax = rng.uniform(60.0, 80.0)
    centre = np.array([W / 2 + rng.uniform(-70, 70) + 60, H / 2 + rng.uniform(-50, 40)])
    neck = centre - axis * length / 2
    fundus = centre + axis * length / 2
    ctrl = centre + perp * rng.uniform(-0.14, 0.14) * length
    gc = bezier(neck, ctrl, fundus, 96)
    # Width profile neck -> fundus: narrow neck, Hartmann's pouch bulge, body, round fundus.
    prof_u = np.array([0.0, 0.06, 0.16, 0.26, 0.4, 0.65, 0.85, 1.0])
    prof_w = np.array([0.26, 0.45, 0.72, 0.7, 0.84, 1.0, 0.98, 0.9])
    prof_w = prof_w * (1 + rng.uniform(-0.06, 0.06, prof_w.shape))
    hw = wmax * np.interp(np.linspace(0, 1, len(gc)), prof_u, prof_w)
    gb = Tube(gc, hw)
    nrm = gb.normals()
    liver_sign = -1.0 if nrm[:, 1].mean() > 0 else 1.0  # the liver bed faces up (y < 0)
    # Fundus cap: half circle from the liver side round the tip to the free side.
    t_end = gb.tangents()[-1]
    n_end = nrm[-1] * liver_sign
    ang = np.linspace(0, np.pi, 24)[1:-1, None]
    cap = gc[-1] + hw[-1] * (n_end * np.cos(ang) + t_end * np.sin(ang))
    side_l = gc + nrm * liver_sign * hw[:, None]
    side_f = gc - nrm * liver_sign * hw[:, None]
    outline = np.concatenate([side_l, cap, side_f[::-1]])

    # Liver free edge: above the neck and Calot's triangle, passing under the body, to the right.
    up = nrm[0] * liver_sign
    e1 = neck + up * (hw[0] + rng.uniform(55, 85)) + axis * rng.uniform(-20, 10)
    pb, _, nb, hb = gb.at(rng.uniform(0.5, 0.65))
    e2 = pb - nb * liver_sign * hb * rng.uniform(0.1, 0.6)
    xs_k = np.array([-50.0, e1[0], e2[0], W + 50.0])
    ys_k = np.array([e1[1] - rng.uniform(30, 90), e1[1], e2[1], e2[1] + rng.uniform(-80, 30)])
    order = np.argsort(xs_k)
    xs = np.arange(W, dtype=np.float64)
    edge = np.interp(xs, xs_k[order], ys_k[order])
    edge = cv2.GaussianBlur(edge[None, :], (0, 0), 60).ravel()
    wig = rng.standard_normal(W // 64 + 3)
    edge += 9 * np.interp(xs, np.arange(len(wig)) * 64.0 - 64, wig)
    edge = cv2.GaussianBlur(edge[None, :], (0, 0), 12).ravel()

    # Common bile duct: roughly vertical, left of the neck, emerging from under the liver.
    xc = neck[0] - rng.uniform(150, 215)
    top = np.array([xc + rng.uniform(-25, 25), edge[int(np.clip(xc, 0, W - 1))] - 20])
    bot = np.array([xc + rng.uniform(-60, 40), H + 60.0])
    cbd = Tube(bezier(top, (top + bot) / 2 + [rng.uniform(-30, 30), 0], bot, 64),
               np.full(64, rng.uniform(10.0, 13.0)))
    # Junction with the cystic duct, below the liver edge and below the neck.
    yj = max(neck[1] + rng.uniform(50, 115), top[1] + 110)
    vj = np.clip((yj - top[1]) / (bot[1] - top[1]), 0.15, 0.6)
    junction, _, _, _ = cbd.at(vj)
    # Cystic duct: out of the neck along the gallbladder axis, then bending down to the junction.
    d_ctrl = neck - axis * rng.uniform(50, 90) - up * rng.uniform(0, 30)
    dc = bezier(neck + axis * 6, d_ctrl, junction, 64)
    dhw = rng.uniform(6.5, 8.5)
    duct = Tube(dc, dhw * np.interp(np.linspace(0, 1, 64), [0, 0.2, 1], [1.7, 1.0, 0.95]))
    # Cystic artery: from the gallbladder's liver side near the neck, across the triangle.
    pa, _, na, ha = gb.at(rng.uniform(0.1, 0.18))
    a0 = pa + na * liver_sign * ha * 0.85
    ja = top + (junction - top) * rng.uniform(0.15, 0.45) + [rng.uniform(5, 25), 0]
    a_ctrl = (a0 + ja) / 2 + up * rng.uniform(-5, 30)
    artery = Tube(bezier(a0, a_ctrl, ja, 64), np.full(64, rng.uniform(3.5, 5.0)))
    # Calot's triangle and its fat: lobules scattered inside, avoiding nothing (they cover vessels).
    e_top = np.array([junction[0] + 20, edge[int(np.clip(junction[0] + 20, 0, W - 1))] + 8])
    calot = np.stack([neck + up * hw[0] * 0.3, junction, e_top])
    fat = []
    for _ in range(int(rng.integers(24, 36))):
        w = rng.dirichlet([2.0, 2.0, 2.0])
        c = w @ calot
        fat.append((c[0], c[1], rng.uniform(8, 20), rng.uniform(6, 14), rng.uniform(0, 180)))
    # Adhesion bands: from the free side of the gallbladder out to the omentum. The first leaves
    # Hartmann's pouch (the cholecysto-duodenal band scissors divide before the duct is cut);
    # zero to two more leave the body or fundus.
    bands = []
    for k in range(1 + int(rng.integers(0, 3))):
        ub = rng.uniform(0.22, 0.34) if k == 0 else rng.uniform(0.42, 0.95)
        p0, t0, n0, h0 = gb.at(ub)
        out = -n0 * liver_sign
        ang = np.deg2rad(rng.uniform(-35, 35))
        d = np.array([out[0] * np.cos(ang) - out[1] * np.sin(ang), out[0] * np.sin(ang) + out[1] * np.cos(ang)])
        start = p0 + out * h0 * 0.8
        end = start + d * rng.uniform(80, 140)
        mid = (start + end) / 2 + t0 * rng.uniform(-15, 15)
        bc = bezier(start, mid, end, 48)
        bw = np.interp(np.linspace(0, 1, 48), [0, 0.2, 0.5, 0.8, 1], [8, 4.5, 3.8, 4.5, 9])
        bands.append(Tube(bc, bw * rng.uniform(0.8, 1.25)))
    # Per-patient colour variation (RGB, 0-255).
    palette = {
        "liver": np.array([128, 42, 34]) * rng.uniform(0.85, 1.1) + rng.uniform(-8, 8, 3),
        "gb": np.array([142, 152, 124]) + rng.uniform(-16, 16, 3),
        "fat": np.array([222, 186, 104]) + rng.uniform(-14, 14, 3),
        "omentum": np.array([214, 170, 96]) + rng.uniform(-14, 14, 3),
        "bowel": np.array([196, 118, 104]) + rng.uniform(-14, 14, 3),
        "duct": np.array([214, 200, 160]) + rng.uniform(-10, 10, 3),
        "artery": np.array([182, 78, 66]) + rng.uniform(-10, 10, 3),
    }
    return Anatomy(gb, outline, liver_sign, edge, cbd, duct, artery, calot, tuple(fat), tuple(bands), palette)


# ---------------------------------------------------------------------------- texture


def fbm(rng: np.random.Generator, h: int, w: int, octaves) -> np.ndarray:
    """(h, w) float32 smooth noise: sum of bicubically upsampled Gaussian grids (cell px, amp)."""
    out = np.zeros((h, w), np.float32)
    for cell, amp in octaves:
        gh, gw = h // cell + 4, w // cell + 4
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        up = cv2.resize(g, (gw * cell, gh * cell), interpolation=cv2.INTER_CUBIC)
        out += amp * up[cell:cell + h, cell:cell + w]
    return out


def _mask(shape, polys=(), ellipses=(), lines=()) -> np.ndarray:
    """uint8 mask of filled polygons (N, 2), ellipses (cx, cy, ax, ay, deg), polylines (pts, px)."""
    m = np.zeros(shape, np.uint8)
    for p in polys:
        cv2.fillPoly(m, [np.round(p * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
    for cx, cy, ax, ay, deg in ellipses:
        cv2.ellipse(m, (int(cx * 16), int(cy * 16)), (int(ax * 16), int(ay * 16)), deg, 0, 360, 255, -1,
                    cv2.LINE_AA, shift=4)
    for pts, th in lines:
        cv2.polylines(m, [np.round(pts).astype(np.int32)], False, 255, int(th), cv2.LINE_AA)
    return m


def _bulge(mask: np.ndarray, r: float) -> np.ndarray:
    """Rounded height profile of a mask: 0 at its edge, 1 at depth r and beyond."""
    d = cv2.distanceTransform((mask > 127).astype(np.uint8), cv2.DIST_L2, 5)
    x = np.clip(d / r, 0, 1)
    return np.sqrt(1 - (1 - x) ** 2).astype(np.float32)


def _septa(n: np.ndarray, width: float) -> np.ndarray:
    """Thin network lines where smooth noise crosses zero (fat lobule borders, vessels)."""
    return np.exp(-((n / width) ** 2)).astype(np.float32)


class _Canvas:
    """Float RGB world plus height and gloss maps, painted organ by organ inside mask bounding boxes."""

    def __init__(self, h, w, scale=1.0):
        self.scale = scale
        self.rgb = np.zeros((h, w, 3), np.float32)
        self.height = np.zeros((h, w), np.float32)
        self.gloss = np.zeros((h, w), np.float32)

    def paint(self, mask_u8, base, tints=(), alpha=1.0, bulge=None, relief=(), gloss=None):
        """Alpha-composite colour base * (1 + sum noise * gain) through a mask, in its bounding box.

        tints: ((noise (H, W), per-channel gain (3,)), ...). The painted surface rests on the
        smoothed surface beneath it (so the relief of lower layers does not show through), plus
        bulge = (height, radius) (a rounded profile from the mask's edge) plus relief:
        ((noise (H, W), amplitude), ...). gloss: the wetness of the painted area.
        """
        ys, xs = np.nonzero(mask_u8[::4, ::4])
        if len(ys) == 0:
            return
        y0, y1 = max(ys.min() * 4 - 4, 0), min(ys.max() * 4 + 8, mask_u8.shape[0])
        x0, x1 = max(xs.min() * 4 - 4, 0), min(xs.max() * 4 + 8, mask_u8.shape[1])
        win = np.s_[y0:y1, x0:x1]
        m = mask_u8[win]
        a = m.astype(np.float32) * np.float32(alpha / 255.0)
        f = np.ones((y1 - y0, x1 - x0, 3), np.float32)
        for n, gain in tints:
            f += n[win][..., None] * np.asarray(gain, np.float32)
        c = f * np.asarray(base, np.float32)
        sub = self.rgb[win]
        sub += (c - sub) * a[..., None]
        if bulge is not None or relief:
            old = self.height[win]
            k = 2 * int(20 * self.scale) + 1
            h = cv2.blur(old, (k, k))
            if bulge is not None:
                h += np.float32(bulge[0]) * _bulge(m, bulge[1] * self.scale)
            for n, amp in relief:
                h += np.float32(amp) * n[win]
            old += (h - old) * a
        if gloss is not None:
            g = self.gloss[win]
            g += (np.float32(gloss) - g) * a


def _blobs(n: np.ndarray, level: float, sharp: float) -> np.ndarray:
    """Soft 0..1 blobs where smooth noise exceeds a level (fat lobules)."""
    return np.clip((n - level) * sharp + 0.5, 0, 1).astype(np.float32)


def render_world(anat: Anatomy, rng: np.random.Generator, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Paint the patient once: (RGB uint8 (H, W, 3), specular uint8 (H, W)) world textures.

    The texture has `scale` px per world unit (H = round(WORLD_H * scale)); every length below is
    in world units and scaled here, so a smaller texture shows the same patient.
    """
    sc = float(scale)
    H, W = int(round(WORLD_H * sc)), int(round(WORLD_W * sc))
    pal = anat.palette
    cv = _Canvas(H, W, sc)

    def nz(octaves):  # fbm with cell sizes in world units
        return fbm(rng, H, W, [(max(int(round(c * sc)), 1), a) for c, a in octaves])

    def mask(polys=(), ellipses=()):
        return _mask((H, W), polys=[np.asarray(p) * sc for p in polys],
                     ellipses=[(cx * sc, cy * sc, ax * sc, ay * sc, d) for cx, cy, ax, ay, d in ellipses])

    def soften(m, sigma):
        return cv2.GaussianBlur(m, (0, 0), max(sigma * sc, 0.3))

    big = nz([(256, 0.6), (96, 0.4)])
    mid = nz([(40, 0.6), (16, 0.4)])
    fine = nz([(6, 0.6), (3, 0.4)])
    lob = _blobs(nz([(8, 0.7), (20, 0.4)]), 0.0, 1.1)   # fat lobules
    full = np.full((H, W), 255, np.uint8)

    # Background below the liver: omentum (lobulated fat over reddish septa), bowel loops.
    cv.paint(full, pal["omentum"], [(big, (0.12, 0.15, 0.2)), (mid, (0.05, 0.06, 0.08)),
                                    (1 - lob, (-0.08, -0.2, -0.25))], relief=[(lob, 0.15), (big, 0.3)], gloss=0.3)
    ves_o = _septa(nz([(60, 0.7), (24, 0.3)]), 0.025) * np.clip(big + 0.8, 0, 1)
    cv.rgb += (np.array([165, 62, 55], np.float32) - cv.rgb) * (0.6 * ves_o)[..., None]
    for _ in range(int(rng.integers(1, 3))):
        c = (rng.uniform(0.1, 0.9) * WORLD_W, rng.uniform(0.75, 1.0) * WORLD_H)
        m = soften(mask(ellipses=[(c[0], c[1], rng.uniform(120, 220), rng.uniform(60, 100), rng.uniform(-20, 20))]), 6)
        cv.paint(m, pal["bowel"], [(mid, (0.1, 0.1, 0.1)), (big, (0.1, 0.1, 0.1))], 0.95,
                 bulge=(2.0, 60), gloss=0.7)

    # Liver: everything above its free edge, smooth and glossy with a rounded rim.
    yy = np.arange(H, dtype=np.float32)[:, None]
    edge = np.interp((np.arange(W) + 0.5) / sc, np.arange(WORLD_W), anat.liver_edge).astype(np.float32) * sc
    liver = (np.clip((edge[None, :] - yy) * 64 + 128, 0, 255)).astype(np.uint8)
    cv.paint(liver, pal["liver"], [(big, (0.14, 0.1, 0.1)), (mid, (0.06, 0.05, 0.05)), (fine, (0.03, 0.03, 0.03))],
             bulge=(2.5, 90), relief=[(big, 0.5), (mid, 0.05), (fine, 0.04)], gloss=1.0)

    # Common bile duct, partly veiled by peritoneum and fat.
    m = mask(polys=[anat.cbd.outline()])
    cv.paint(m, pal["duct"] * [0.9, 0.98, 0.85], [(mid, (0.06, 0.06, 0.06)), (big, (0.1, 0.1, 0.1))], 0.5,
             bulge=(0.8, 10), gloss=0.7)

    fat_t = [(big, (0.08, 0.1, 0.16)), (mid, (0.05, 0.07, 0.1)), (1 - lob, (-0.04, -0.1, -0.14))]
    lobes = list(anat.fat)
    cut = len(lobes) * 2 // 3
    m = mask(ellipses=lobes[:cut])
    cv.paint(m, pal["fat"], fat_t, 1.0, bulge=(0.6, 12), relief=[(lob, 0.15)], gloss=0.5)
    # Cystic duct and artery (tubes), then the rest of the fat over parts of them.
    m = mask(polys=[anat.duct.outline()])
    cv.paint(m, pal["duct"], [(mid, (0.05, 0.05, 0.05))], 1.0, bulge=(1.0, 7), gloss=0.8)
    m = mask(polys=[anat.artery.outline()])
    cv.paint(m, pal["artery"], [(mid, (0.08, 0.08, 0.08))], 1.0, bulge=(0.6, 4), gloss=0.8)
    m = mask(ellipses=lobes[cut:])
    cv.paint(m, pal["fat"], fat_t, 0.85, bulge=(0.6, 10), relief=[(lob, 0.15)], gloss=0.5)

    # Gallbladder: olive/blue-grey serosa with a network of small vessels.
    m = mask(polys=[anat.gb_outline])
    ves = _septa(nz([(48, 0.7), (20, 0.3)]), 0.03) * np.clip(mid + 0.6, 0, 1)
    cv.paint(m, pal["gb"], [(big, (0.06, 0.08, 0.12)), (mid, (0.04, 0.04, 0.05)), (ves, (0.2, -0.3, -0.2))],
             1.0, bulge=(3.0, 60), relief=[(fine, 0.02)], gloss=1.0)

    # Dissection front: whitish areolar strip along the liver bed, with cautery char spots.
    g = anat.gb
    nrm = g.normals() * anat.liver_sign
    sel = slice(int(0.12 * len(g.center)), int(0.92 * len(g.center)))
    wob = 3 * np.sin(np.linspace(0, rng.uniform(6, 14), sel.stop - sel.start) + rng.uniform(0, 6))[:, None]
    inner = g.center[sel] + nrm[sel] * (g.halfwidth[sel, None] - 4)
    outer = g.center[sel] + nrm[sel] * (g.halfwidth[sel, None] + 9 + wob)
    m = soften(mask(polys=[np.concatenate([inner, outer[::-1]])]), 1.5)
    streak = _septa(nz([(5, 1.0)]), 0.3)
    cv.paint(m, [232, 212, 196], [(streak, (-0.15, -0.25, -0.25)), (mid, (0.05, 0.05, 0.05))], 0.85,
             bulge=(0.3, 2), gloss=0.5)
    char = []
    for _ in range(int(rng.integers(4, 9))):
        p, _, n = anat.front(rng.uniform(0.15, 0.9))
        q = p + n * rng.uniform(-3, 6)
        char.append((q[0], q[1], rng.uniform(2, 6), rng.uniform(1.5, 3.5), rng.uniform(0, 180)))
    cv.paint(mask(ellipses=char), [70, 46, 34], alpha=0.8)

    # Adhesion bands: translucent white fibrous membranes.
    fib = _septa(nz([(4, 1.0)]), 0.4)
    for b in anat.bands:
        m = soften(mask(polys=[b.outline()]), 1.2)
        cv.paint(m, [240, 232, 222], [(fib, (-0.12, -0.14, -0.16))], 0.6, bulge=(0.4, 3), gloss=0.7)

    # Shading: coaxial light, Lambert + ambient occlusion; specular as its own layer. Heights are
    # in world units: the slope per texture px is rescaled by `sc`.
    hmap = cv2.GaussianBlur(cv.height, (0, 0), max(1.5 * sc, 0.5)) * np.float32(14.0 * sc)
    gx = cv2.Sobel(hmap, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(hmap, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    inv = 1.0 / np.sqrt(1 + gx**2 + gy**2)
    light = np.array([0.2, -0.3, 1.0], np.float32)
    light /= np.linalg.norm(light)
    diffuse = np.clip((-gx * light[0] - gy * light[1] + light[2]) * inv, 0, 1)
    ao = np.clip((cv2.GaussianBlur(cv.height, (0, 0), 14 * sc) - cv.height) * 0.4, 0, 0.45)
    shade = (0.3 + 0.8 * diffuse) * (1 - ao)
    rgb = np.clip(cv.rgb * shade[..., None], 0, 255).astype(np.uint8)
    # The half vector is tilted so that only surfaces sloping towards it shine: highlight bands on
    # the organs' bulges and glints on their fine relief, not on every flat patch.
    half = np.array([0.22, -0.28, 1.0], np.float32)
    half /= np.linalg.norm(half)
    ndoth = np.clip((-gx * half[0] - gy * half[1] + half[2]) * inv, 0, 1)
    # wet patches: glints cluster where the large-scale noise is high, not uniformly like snow
    spec = cv.gloss * (ndoth**70) * np.clip(0.5 + 1.2 * fine, 0, 2) * np.clip(0.35 + 1.1 * big, 0.05, 1.3)
    spec = np.clip(spec * 260, 0, 255).astype(np.uint8)
    return rgb, spec


# ---------------------------------------------------------------------------- targets


@dataclass(frozen=True)
class Target:
    """An event's target: quadrilateral (4, 2) in world units, the site's name and its main direction."""

    quad: np.ndarray
    site: str
    direction: np.ndarray       # unit tangent of the tissue at the target
    clips: tuple = ()           # clips to draw for this event: ((point, tangent, halfwidth), ...)


def _quad(p, t, half_along, half_across, rng, jitter=0.12) -> np.ndarray:
    n = np.array([-t[1], t[0]])
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64)
    corners = corners * (1 + rng.uniform(-jitter, jitter, (4, 2)))
    return p + corners[:, :1] * half_along * t + corners[:, 1:] * half_across * n


def _in_triangle(p, tri, shrink=0.0) -> bool:
    c = tri.mean(axis=0)
    a, b, d = c + (tri - c) * (1 - shrink)
    v0, v1, v2 = d - a, b - a, p - a
    den = v0[0] * v1[1] - v1[0] * v0[1]
    s = (v2[0] * v1[1] - v1[0] * v2[1]) / den
    t = (v0[0] * v2[1] - v2[0] * v0[1]) / den
    return s >= 0 and t >= 0 and s + t <= 1


def _dist_to(tube: Tube, p) -> float:
    return float(np.min(np.linalg.norm(tube.center - p, axis=1) - tube.halfwidth))


def fat_point(anat: Anatomy, rng: np.random.Generator, concentration: float):
    """(point, random direction) in Calot's-triangle fat, clear of the duct and the artery; the
    larger `concentration` (Dirichlet, per corner), the nearer the triangle's middle."""
    for _ in range(200):
        p = rng.dirichlet([concentration] * 3) @ anat.calot
        if (_in_triangle(p, anat.calot, 0.15) and _dist_to(anat.duct, p) > 12
                and _dist_to(anat.artery, p) > 10):
            break
    ang = rng.uniform(0, np.pi)
    return p, np.array([np.cos(ang), np.sin(ang)])


def site_point(anat: Anatomy, site: str, rng: np.random.Generator):
    """(point, tangent) of a random location of a named site (targets and decoy sites)."""
    if site == "front":
        p, t, _ = anat.front(rng.uniform(0.25, 0.85))
        return p, t
    if site in ("fundus", "infundibulum"):
        u = rng.uniform(0.86, 0.95) if site == "fundus" else rng.uniform(0.12, 0.25)
        p, t, n, hw = anat.gb.at(u)
        off = rng.uniform(-0.35, 0.35) if site == "fundus" else rng.uniform(-0.55, 0.05)
        return p + n * anat.liver_sign * hw * off, t
    if site == "fat":
        return fat_point(anat, rng, 2.0)
    if site == "band":
        b = anat.bands[int(rng.integers(len(anat.bands)))]
        p, t, _, _ = b.at(rng.uniform(0.35, 0.65))
        return p, t
    if site in ("duct", "artery"):
        tube = anat.duct if site == "duct" else anat.artery
        p, t, _, _ = tube.at(rng.uniform(0.3, 0.6))
        return p, t
    raise ValueError(f"unknown site {site!r}")


def sample_target(anat: Anatomy, pair: int, rng: np.random.Generator) -> Target:
    """The target quadrilateral of an event of pair index `pair` (constants.PAIRS order).

    Each pair's target lies on its own anatomical landmark, within a narrow stretch of it: which
    landmark the prompt names is what decides the answer, not chance along a long structure.
    Every event but the clipper's shows the duct (or artery) already clipped, as a cut needs: so
    the clips tell neither the scissors' action nor, for a dissection, which tool dissects.
    """
    if pair in (0, 1, 2, 3):  # the dissections and the grasp, beside the duct clipped for division
        if pair == 0:  # dissect-hook: on the gallbladder-liver dissection front, along the body
            p, t, n = anat.front(rng.uniform(0.42, 0.62))
            p = p + n * rng.uniform(-2, 3)
            quad, site = _quad(p, t, *_QUAD_FRONT, rng), "front"
        elif pair == 1:  # dissect-grasper: blunt dissection of Calot's-triangle fat, near its middle
            p, t = fat_point(anat, rng, 8.0)
            quad, site = _quad(p, t, *_QUAD_FAT, rng), "fat"
        elif pair == 2:  # dissect-scissors: divide the band from Hartmann's pouch, at its middle
            p, t, _, hw = anat.bands[0].at(rng.uniform(0.42, 0.58))
            quad, site = _quad(p, t, 8.0, hw + 5, rng), "band"
        else:  # grasp-grasper: Hartmann's pouch (lateral traction) or the fundus (retraction)
            site = "fundus" if rng.random() < GRASP_FUNDUS else "infundibulum"
            p, t = site_point(anat, site, rng)
            quad = _quad(p, t, *_QUAD_GB, rng)
        return Target(quad, site, t, _clipped_tube(anat, rng)[-1])
    if pair == 4:  # clip-clipper: across the cystic duct (or artery)
        site = "duct" if rng.random() < 0.75 else "artery"
        tube = anat.duct if site == "duct" else anat.artery
        v = rng.uniform(0.38, 0.52)
        p, t, _, hw = tube.at(v)
        clips = ()
        if rng.random() < 0.5:  # a clip already placed on the bile-duct side
            q, tq, _, hq = tube.at(v + rng.uniform(0.15, 0.25))
            clips = ((q, tq, hq),)
        return Target(_quad(p, t, 5.0, hw + 6, rng, 0.08), site, t, clips)
    if pair == 5:  # cut-scissors: on the duct between placed clips
        site, tube, v, gap, clips = _clipped_tube(anat, rng)
        p, t, _, hw = tube.at(v)
        return Target(_quad(p, t, gap * tube.length * 0.28, hw + 4, rng, 0.08), site, t, clips)
    raise ValueError(f"unknown pair index {pair}")


def _clipped_tube(anat: Anatomy, rng: np.random.Generator):
    """(site, tube, v, gap, clips): a duct (or artery) clipped for division at arc position v,
    two clips `gap` apart around v (gap in arc fraction) and a third on the bile-duct side."""
    site = "duct" if rng.random() < 0.8 else "artery"
    tube = anat.duct if site == "duct" else anat.artery
    v = rng.uniform(0.38, 0.55)
    gap = rng.uniform(18, 26) / tube.length
    # Two clips on the bile-duct side (v grows towards it), one on the specimen side.
    ws = (v - gap / 2, v + gap / 2, v + gap / 2 + rng.uniform(9, 13) / tube.length)
    clips = tuple((tube.at(w)[0], tube.at(w)[1], tube.at(w)[3]) for w in ws)
    return site, tube, v, gap, clips


def draw_clips(rgb: np.ndarray, clips, scale: float = 1.0) -> np.ndarray:
    """A copy of the world texture (`scale` px per world unit) with titanium clips across their tubes."""
    out = rgb.copy()
    sc = float(scale)
    for p, t, hw in clips:
        p, t = np.asarray(p, np.float64) * sc, np.asarray(t, np.float64)
        n = np.array([-t[1], t[0]])
        half, th = (hw + 5.0) * sc, 2.6 * sc
        body = np.array([p - n * half - t * th, p + n * half - t * th, p + n * half + t * th, p - n * half + t * th])
        cv2.fillPoly(out, [np.round(body * 16).astype(np.int32)], (120, 122, 128), cv2.LINE_AA, shift=4)
        h2 = half - sc
        core = np.array([p - n * h2 - t * 1.2 * sc, p + n * h2 - t * 1.2 * sc, p + n * h2 + t * 0.6 * sc,
                         p - n * h2 + t * 0.6 * sc])
        cv2.fillPoly(out, [np.round(core * 16).astype(np.int32)], (214, 216, 222), cv2.LINE_AA, shift=4)
        a_, b_ = p - n * (half - 2 * sc) - t * 0.6 * sc, p + n * (half - 2 * sc) - t * 0.6 * sc
        cv2.line(out, tuple(int(v) for v in np.round(a_ * 16)), tuple(int(v) for v in np.round(b_ * 16)),
                 (250, 250, 252), 1, cv2.LINE_AA, shift=4)
    return out
