"""One event's plan: camera path, instrument paths, occlusion and effects, before any pixel is drawn.

Times are frame indices. `first` is the first usable pre-action frame and `onset` the action
onset; the acting tool's working point reaches the target centroid exactly at `onset`.
View sizes scale with the frame width relative to `REF_WIDTH`, so a small test config shows the
same scene as the default one.

Why one module: an event's plan is one seeded sequence of draws; split over files, the order
of the draws, on which every benchmark byte depends, would be hard to see.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from affordtissue.constants import PAIRS
from affordtissue.synth.anatomy import Anatomy, Target, site_point
from affordtissue.synth.tools import TIP_LENGTH

REF_WIDTH = 426.0               # view sizes below are in px of a frame this wide
ZOOM = (0.62, 0.92)             # view px per world unit at REF_WIDTH
ROLL_DEG = 22.0                 # per-event base roll, +-
VIGNETTE = (0.49, 0.55)         # scope circle radius, fraction of the frame width
MARGIN_PX = 3.0                 # target polygon kept this far inside the frame and the circle
N_TOOLS_P = (0.2, 0.5, 0.3)     # probability of 1, 2, 3 instruments
ENTER_RATE = 0.3                # acting tool enters the view during the pre-action range
LEAD_PAN_RATE = 0.35            # the camera pans onto the target during the lead-in
APPROACH_S = (0.9, 2.0)         # acting tool's final approach lasts this long
FAR_FRAC = (0.3, 0.55)          # before it, its tip is this far from the target (frame widths)
OCCLUDE_S = (0.8, 1.2)          # occlusion covers the last this-many seconds before onset
OCCLUDERS = ("tool", "smoke", "flap")
# The camera holder keeps the view still while the surgeon works and moves it now and then: still
# views of CAMERA_DWELL_S between moves of CAMERA_MOVE_S along the pan/zoom/roll path. (A view
# drifting all the time smeared the context frames: the clip lost to the target frame alone
# wherever the target moved over 60 px across the context, 43% of the scored frames.)
CAMERA_DWELL_S = (1.0, 2.5)
CAMERA_MOVE_S = (0.6, 1.4)
# Smoke-out: cautery smoke fills the whole view for a while, at any time of the pre-action range,
# then clears. The target frame then shows nothing of the scene, and neither does the smoke mark
# where the target is (a local occluder sits on it): only the context frames from before it do.
SMOKEOUT_START_S = (-0.9, 1.0)  # dense from this long after `first` (negative: before) .. to this long before onset
SMOKEOUT_HOLD_S = (0.6, 1.1)    # fully dense this long
SMOKEOUT_RISE_S, SMOKEOUT_FALL_S = 0.25, 0.4
SMOKEOUT_PRE_HOLD_S = 0.6       # the camera stands still from this long before the smoke rises until it has cleared
HAZE_RATE = 0.2                 # events with a drifting veil of smoke
DEFOCUS_RATE = 0.3              # events with a short loss of focus
TOOL_SCALE = (1.15, 1.45)           # px per tool-tip unit at REF_WIDTH
REST_OPENING = (0.05, 0.3)          # jaw opening of the acting tool before its final approach

# Sites each tool type works on (targets of its pairs): decoys for non-acting instruments.
TOOL_SITES = {
    "hook": ("front",),
    "grasper": ("fundus", "infundibulum", "fat"),
    "scissors": ("band", "duct"),
    "clipper": ("duct", "artery"),
}


def smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _gauss_smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 with edge padding (x: (n,) or (n, d))."""
    if sigma <= 0:
        return x
    r = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    pad = np.pad(x, [(r, r)] + [(0, 0)] * (x.ndim - 1), mode="edge")
    if x.ndim == 1:
        return np.convolve(pad, k, mode="valid")
    return np.stack([np.convolve(pad[:, j], k, mode="valid") for j in range(x.shape[1])], axis=1)


def smooth_noise(rng: np.random.Generator, n: int, frames_per_key: float, dims: int = 1) -> np.ndarray:
    """(n,) or (n, dims) smooth random signal of about unit amplitude, one key per frames_per_key."""
    k = int(np.ceil(n / frames_per_key)) + 2
    keys = rng.standard_normal((k, dims))
    t = np.arange(n) / frames_per_key
    x = np.stack([np.interp(t, np.arange(k), keys[:, j]) for j in range(dims)], axis=1)
    x = _gauss_smooth(x, 0.35 * frames_per_key)
    return x[:, 0] if dims == 1 else x


def rot(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def apply(M: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Affine maps M (n, 2, 3) applied to points (k, 2) -> (n, k, 2); or M (2, 3) -> (k, 2)."""
    pts = np.asarray(pts, np.float64)
    return pts @ M[..., :2].swapaxes(-1, -2) + M[..., None, :, 2]


def inside_view(pts: np.ndarray, width: int, height: int, radius: float, margin: float) -> np.ndarray:
    """Bool per point (..., 2): inside the frame and the scope circle, `margin` px in."""
    c = np.array([width / 2.0, height / 2.0])
    ok_rect = ((pts[..., 0] >= margin) & (pts[..., 0] <= width - margin)
               & (pts[..., 1] >= margin) & (pts[..., 1] <= height - margin))
    ok_circ = np.linalg.norm(pts - c, axis=-1) <= radius - margin
    return ok_rect & ok_circ


@dataclass
class Camera:
    """World -> view affine per frame (n, 2, 3), its zoom (n,) and the scope circle radius."""

    M: np.ndarray
    zoom: np.ndarray
    roll: np.ndarray
    radius: float
    target_view: np.ndarray     # (n, 2) target centroid in view px
    lead_pan: bool = False      # the lead-in starts looking elsewhere and pans onto the target


def hold_time(n: int, holds, sigma: float) -> np.ndarray:
    """(n,) warped time that stands still over each (h0, h1) frame range of `holds` and runs on
    after it: a path read at these times pauses there and resumes unbroken. The stops and the
    restarts are eased (Gaussian, `sigma` frames) outside each (h0, h1), over the 3 sigma before
    h0 and after h1; ranges that meet once eased are merged."""
    t = np.arange(n, dtype=np.float64)
    if not holds:
        return t
    spans = []
    for h0, h1 in sorted((max(float(a) - 3 * sigma, 0.0), float(b) + 3 * sigma) for a, b in holds):
        if spans and h0 <= spans[-1][1]:
            spans[-1][1] = max(spans[-1][1], h1)
        else:
            spans.append([h0, h1])
    tau = t - sum(np.clip(t - h0, 0.0, h1 - h0) for h0, h1 in spans)
    return np.maximum(_gauss_smooth(tau, sigma), 0.0) if sigma > 0 else tau


def dwell_holds(rng: np.random.Generator, n: int, fps: float) -> list[tuple[float, float]]:
    """The camera holder's rhythm: the view kept still for CAMERA_DWELL_S, then a move of
    CAMERA_MOVE_S, and so on over n frames, starting at a random phase."""
    holds, t = [], -rng.uniform(0, CAMERA_DWELL_S[1]) * fps
    while t < n:
        d = rng.uniform(*CAMERA_DWELL_S) * fps
        holds.append((max(t, 0.0), min(t + d, n - 1.0)))
        t += d + rng.uniform(*CAMERA_MOVE_S) * fps
    return [h for h in holds if h[1] > h[0]]


def _warp(x: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """A per-frame signal (n,) or (n, d) read at warped times tau (n,), linearly interpolated."""
    t = np.arange(len(x), dtype=np.float64)
    if x.ndim == 1:
        return np.interp(tau, t, x)
    return np.stack([np.interp(tau, t, x[:, j]) for j in range(x.shape[1])], axis=1)


def plan_camera(rng, quad: np.ndarray, n: int, first: int, onset: int, fps: float,
                width: int, height: int, hold=None, also: np.ndarray | None = None) -> Camera:
    """A smooth pan/zoom/roll path keeping the target polygon in view from `first` to `onset`.

    `hold`: [(h0, h1)] frame ranges the camera stands still over (the holder waits out a smoke-out),
    besides the holder's own rhythm of still views and moves (`dwell_holds`).
    `also`: world points (k, 2) to keep in view over the same frames too: of the paths that keep the
    target in view, the first that keeps all of them, else the one that keeps the most."""
    tau = hold_time(n, list(hold or []) + dwell_holds(rng, n, fps), 0.1 * fps)   # eased over 0.3 s either side
    ref = width / REF_WIDTH
    radius = rng.uniform(*VIGNETTE) * width
    centre = np.array([width / 2.0, height / 2.0])
    T = quad.mean(axis=0)
    r_quad = float(np.max(np.linalg.norm(quad - T, axis=1)))
    best = None
    for attempt in range(30):
        zoom = _warp(ref * rng.uniform(*ZOOM) * np.exp(0.11 * smooth_noise(rng, n, 1.6 * fps)), tau)
        roll = _warp(np.deg2rad(rng.uniform(-ROLL_DEG, ROLL_DEG)) + 0.12 * smooth_noise(rng, n, 2.0 * fps), tau)
        r_poly = r_quad * zoom.max() + MARGIN_PX + 1.0
        hx, hy, hr = width / 2 - r_poly, height / 2 - r_poly, radius - r_poly
        if min(hx, hy, hr) <= 0:
            raise ValueError(f"target polygon (radius {r_poly:.1f} px) does not fit a {width}x{height} view")

        def safe_point():
            for _ in range(100):
                q = rng.uniform([-hx, -hy], [hx, hy]) * 0.85
                if np.hypot(*q) <= hr * 0.85:
                    return q
            return np.zeros(2)

        step = rng.uniform(0.9, 1.6) * fps
        tk = list(np.arange(0.0, n - 1 + step, step))
        pk = [safe_point() for _ in tk]
        sigma = 0.3 * fps
        lead_pan = rng.random() < LEAD_PAN_RATE and first - 3 * sigma >= 0.6 * fps
        if lead_pan:
            # Start looking elsewhere and pan onto the target during the lead-in.
            a = rng.uniform(0, 2 * np.pi)
            t1 = first - 3 * sigma
            keep = [(t, p) for t, p in zip(tk, pk) if t >= t1]
            tk = [0.0, t1] + [t for t, _ in keep]
            pk = [np.array([np.cos(a), np.sin(a)]) * rng.uniform(0.9, 1.4) * radius, safe_point()] + [p for _, p in keep]
        tk, pk = np.asarray(tk), np.asarray(pk)
        t = np.arange(n)
        p = np.stack([np.interp(t, tk, pk[:, 0]), np.interp(t, tk, pk[:, 1])], axis=1)
        p = _warp(_gauss_smooth(p, sigma), tau)
        # Safety net: clamp the constrained frames into the safe region. A path that needs more
        # than a pixel of it is drawn again: a lead pan that a hold kept from reaching the target
        # by `first` would jump there.
        q = p[first:]
        q0 = q.copy()
        q[:, 0] = np.clip(q[:, 0], -hx, hx)
        q[:, 1] = np.clip(q[:, 1], -hy, hy)
        d = np.linalg.norm(q, axis=1, keepdims=True)
        q *= np.minimum(1.0, hr / np.maximum(d, 1e-9))
        if np.abs(q - q0).max() > 1.0:
            continue
        tv = centre + p
        # view = zoom * R(roll) (w - c) + centre  with the target centroid T at tv.
        R = np.stack([rot(r) for r in roll]) * zoom[:, None, None]
        c = T[None] - np.einsum("nji,nj->ni", R, tv - centre) / zoom[:, None] ** 2
        M = np.concatenate([R, (centre[None] - np.einsum("nij,nj->ni", R, c))[:, :, None]], axis=2)
        track = apply(M, quad)
        if inside_view(track[first:onset + 1], width, height, radius, MARGIN_PX).all():
            cam = Camera(M, zoom, roll, radius, tv, bool(lead_pan))
            kept = 1.0 if also is None else \
                inside_view(apply(M, also)[first:onset + 1], width, height, radius, 0.0).mean()
            if kept == 1.0:
                return cam
            if best is None or kept > best[0]:
                best = (kept, cam)
    if best is not None:
        return best[1]
    raise RuntimeError(f"no camera path keeps the target in view after {attempt + 1} tries")


@dataclass
class ToolPath:
    """One instrument over the event: type, role, per-frame tip/entry (view px), opening, scale."""

    kind: str
    role: str                    # acting | hold | decoy | wander | retract | occluder
    tip: np.ndarray              # (n, 2)
    entry: np.ndarray            # (n, 2)
    opening: np.ndarray          # (n,) 0 closed .. 1 open
    scale: np.ndarray            # (n,) px per tip unit
    site: str = ""


@dataclass
class EventPlan:
    pair: int
    target: Target
    camera: Camera
    track: np.ndarray            # (n, 4, 2) float32 target polygon per frame, view px
    tools: list                  # [ToolPath]; drawn in this order (acting tool last but occluders)
    occluder: str                # "" | tool | smoke | flap
    occl_start: int              # first frame of the occlusion (onset - ~1 s); -1 if none
    occl_ramp: int
    occl: dict = field(default_factory=dict)  # beta (n,): occluder ramp 0..1; flap: centre, radius, shape, source, spin
    haze: np.ndarray | None = None       # (n,) veil strength or None
    puff: np.ndarray | None = None       # (n,) cautery smoke at the acting tip (hook) or None
    blur: np.ndarray | None = None       # (n,) Gaussian sigma per frame, px
    smokeout: np.ndarray | None = None   # (n,) 0..1 density of a view-filling smoke-out, or None
    smokeout_frames: tuple = ()          # (first, last) frame where the smoke-out is fully dense
    exposure: float = 1.0
    white: tuple = (1.0, 1.0, 1.0)
    noise: float = 1.0
    acting_start: str = "idle"   # idle (in view, far away) | enter (comes into view after first)
    rival: np.ndarray | None = None  # (k, 2) world centres of the targets of the pairs sharing the tool or the action

    @property
    def acting(self) -> ToolPath:
        return next(tp for tp in self.tools if tp.role == "acting")


def _entry_path(cam: Camera, angle: float, n: int, width: int, height: int) -> np.ndarray:
    """Entry point per frame: a trocar fixed in the world, kept outside the frame."""
    centre = np.array([width / 2.0, height / 2.0])
    hd = np.hypot(width, height) / 2
    e_on = centre + np.array([np.cos(angle), np.sin(angle)]) * 1.3 * hd
    Mi = _invert(cam.M[-1])
    e_w = apply(Mi, e_on[None])[0]
    e = apply(cam.M, e_w[None])[:, 0]
    d = e - centre
    r = np.linalg.norm(d, axis=1, keepdims=True)
    return centre + d * np.maximum(r, 1.15 * hd) / np.maximum(r, 1e-9)


def _pull_out(tip: np.ndarray, entry: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Move tips (n, 2) towards their entry points by a fraction 0.9 * w (n,): out of the frame."""
    return tip + (entry - tip) * (0.9 * w)[:, None]


def _invert(M: np.ndarray) -> np.ndarray:
    A = np.linalg.inv(M[:, :2])
    return np.concatenate([A, (-A @ M[:, 2])[:, None]], axis=1)


def _to_view(cam: Camera, pts_w: np.ndarray) -> np.ndarray:
    """World points per frame (n, 2) -> view (n, 2)."""
    return np.einsum("nij,nj->ni", cam.M[:, :, :2], pts_w) + cam.M[:, :, 2]


def _to_world_dir(cam: Camera, t: int, d_view: np.ndarray) -> np.ndarray:
    d = np.linalg.solve(cam.M[t, :, :2], d_view)
    return d / np.linalg.norm(d)


def _opening(kind: str, action: str, n: int, onset: int, fps: float, rest: float) -> np.ndarray:
    """Jaw opening of the acting tool. Until its final approach it rests at `rest` whatever the
    action (drawn per event, so the jaws do not tell grasp from dissect, or cut from dissect, early)."""
    t = np.arange(n, dtype=np.float64)
    f = float(fps)
    if kind == "hook":
        return np.zeros(n)
    if (kind, action) in (("grasper", "grasp"), ("scissors", "cut"), ("clipper", "clip")):
        # open on the final approach, close on the tissue just after onset
        return (rest + (1 - rest) * smoothstep((t - (onset - 0.8 * f)) / (0.6 * f))
                - smoothstep((t - onset) / (0.25 * f)))
    # blunt dissection (grasper, scissors): tips in at rest, spread after onset
    return rest + (0.85 - rest) * smoothstep((t - onset) / (0.35 * f))


def _approach(rng, cam: Camera, T_w, entry_v, n, first, fps, width, t_arrive, stop_d=0.0):
    """World tip path: idling far away, then an eased approach reaching T_w (+stop_d) at t_arrive."""
    t = np.arange(n, dtype=np.float64)
    d_view = entry_v[t_arrive] - _to_view(cam, np.repeat(T_w[None], n, 0))[t_arrive]
    base = _to_world_dir(cam, t_arrive, d_view)
    ang = np.deg2rad(rng.uniform(-45, 45)) + 0.35 * smooth_noise(rng, n, 1.5 * fps)
    dirs = np.stack([np.cos(ang) * base[0] - np.sin(ang) * base[1], np.sin(ang) * base[0] + np.cos(ang) * base[1]], 1)
    zoom_w = cam.zoom[min(max(first, 0), n - 1)]
    far = rng.uniform(*FAR_FRAC) * width / zoom_w
    D = far * (1 + 0.15 * smooth_noise(rng, n, 0.8 * fps))
    t_a = t_arrive - rng.uniform(*APPROACH_S) * fps
    w = smoothstep((t - t_a) / max(t_arrive - t_a, 1.0))
    D = D * (1 - w) + stop_d * w
    lat = 0.2 * smooth_noise(rng, n, 1.0 * fps) * D
    perp = np.stack([-dirs[:, 1], dirs[:, 0]], 1)
    return T_w[None] + dirs * D[:, None] + perp * lat[:, None]


def plan_smokeout(rng: np.random.Generator, n: int, first: int, onset: int, fps: float):
    """(density (n,), (first, last) fully dense frame) of a smoke-out within the pre-action range."""
    t = np.arange(n, dtype=np.float64)
    rise, fall = max(SMOKEOUT_RISE_S * fps, 1.0), max(SMOKEOUT_FALL_S * fps, 1.0)
    hold = rng.uniform(*SMOKEOUT_HOLD_S) * fps
    lo = max(first + SMOKEOUT_START_S[0] * fps, rise)
    hi = max(onset - SMOKEOUT_START_S[1] * fps - hold, lo)
    d0 = rng.uniform(lo, hi)                      # first fully dense frame (fractional)
    d1 = d0 + hold
    dens = smoothstep((t - (d0 - rise)) / rise) * (1 - smoothstep((t - d1) / fall))
    return dens, (int(np.ceil(d0)), int(np.floor(d1)))


def plan_event(anat: Anatomy, pair: int, occluder: str, rng: np.random.Generator, n: int,
               first: int, onset: int, fps: float, width: int, height: int,
               smokeout: bool = False) -> EventPlan:
    """Draw everything an event shows; the target lies in view from `first` to `onset`.

    `smokeout`: smoke fills the view for a while (`plan_smokeout`), on top of any `occluder`."""
    from affordtissue.synth.anatomy import sample_target

    action, tool = PAIRS[pair]
    if occluder not in ("",) + OCCLUDERS or (occluder == "flap" and tool == "grasper"):
        raise ValueError(f"occluder {occluder!r} for {action}-{tool}: choose from {('',) + OCCLUDERS} "
                         "(a flap is lifted by a non-acting grasper, so not for grasper pairs)")
    target = sample_target(anat, pair, rng)
    # Where the tool's other action (grasper, scissors) and the action's other tools (dissect)
    # would work: framed with the target as far as the camera allows, so that the view does not
    # tell which of the tool's actions comes, nor which tool dissects.
    rival = [sample_target(anat, q, rng).quad.mean(axis=0) for q, (a, k) in enumerate(PAIRS)
             if (k == tool or a == action) and q != pair]
    rival = np.array(rival) if rival else None
    dense, dense_frames = plan_smokeout(rng, n, first, onset, fps) if smokeout else (None, ())
    hold = []
    if smokeout:  # the view before the smoke is the view under it: the context frames show the target where it is
        hold.append((dense_frames[0] - (SMOKEOUT_RISE_S + SMOKEOUT_PRE_HOLD_S) * fps,
                     dense_frames[1] + SMOKEOUT_FALL_S * fps))
    cam = plan_camera(rng, target.quad, n, first, onset, fps, width, height, hold, rival)
    track = apply(cam.M, target.quad).astype(np.float32)
    ref = width / REF_WIDTH
    T_w = target.quad.mean(axis=0)
    t = np.arange(n, dtype=np.float64)
    tscale = rng.uniform(*TOOL_SCALE)

    # Instruments: the acting one plus 0-2 others of other types (the prompt's tool disambiguates).
    n_tools = 1 + int(rng.choice(3, p=N_TOOLS_P))
    if occluder in ("tool", "flap"):
        n_tools = max(n_tools, 2)
    others = [k for k in ("hook", "grasper", "scissors", "clipper") if k != tool]
    rng.shuffle(others)
    if occluder == "flap" and tool != "grasper" and "grasper" not in others[: n_tools - 1]:
        others.remove("grasper")
        others.insert(0, "grasper")
    kinds = others[: n_tools - 1]
    # Entry directions at least 55 degrees apart.
    angles = []
    while len(angles) < n_tools:
        a = rng.uniform(-np.pi, np.pi)
        if all(abs((a - b + np.pi) % (2 * np.pi) - np.pi) > np.deg2rad(55) for b in angles):
            angles.append(a)
    tools = []
    for kind, ang in zip(kinds, angles[1:]):
        entry = _entry_path(cam, ang, n, width, height)
        role = rng.choice(["hold", "decoy", "wander", "retract"], p=[0.45, 0.35, 0.1, 0.1]) if kind == "grasper" \
            else rng.choice(["decoy", "wander", "retract"], p=[0.5, 0.25, 0.25])
        site = ""
        if role in ("hold", "decoy"):
            choices = ("fundus", "infundibulum") if role == "hold" else TOOL_SITES[kind]
            for _ in range(20):
                site = str(rng.choice(choices))
                p_site, _ = site_point(anat, site, rng)
                if np.linalg.norm(p_site - T_w) > 70:
                    break
            else:
                role, site = "wander", ""
        if role == "hold":
            tip_w = p_site[None] + 3.0 * smooth_noise(rng, n, 0.7 * fps, 2)
            opening = np.full(n, 0.02)
        elif role == "decoy":
            t_arr = int(np.clip(onset + rng.uniform(-1.5, 0.3) * fps, first + fps, n - 1))
            tip_w = _approach(rng, cam, p_site, entry, n, first, fps, width, t_arr, stop_d=rng.uniform(6, 30))
            opening = np.clip(0.3 + 0.3 * smooth_noise(rng, n, fps), 0, 1)
        else:
            off = rng.uniform(-np.pi, np.pi)
            anchor = T_w + np.array([np.cos(off), np.sin(off)]) * rng.uniform(90, 170)
            tip_w = anchor[None] + 55.0 * smooth_noise(rng, n, 1.2 * fps, 2)
            opening = np.clip(0.3 + 0.3 * smooth_noise(rng, n, fps), 0, 1)
        tip = _to_view(cam, tip_w)
        if role == "retract":  # withdraw out of the frame towards the trocar
            t_r = rng.uniform(first, onset - 0.5 * fps)
            tip = _pull_out(tip, entry, smoothstep((t - t_r) / fps))
        tools.append(ToolPath(kind, str(role), tip, entry, opening,
                              np.full(n, ref * tscale) * cam.zoom / cam.zoom.mean(), site))

    # The acting tool: far (or out of view) early, at the target at onset, working after it.
    entry = _entry_path(cam, angles[0], n, width, height)
    start = "enter" if rng.random() < ENTER_RATE else "idle"
    tip_w = _approach(rng, cam, T_w, entry, n, first, fps, width, onset)
    post = smoothstep((t - onset) / (0.1 * fps))[:, None]
    if tool == "hook":   # short strokes along the dissection front
        tip_w = tip_w + post * target.direction[None] * (5.0 * np.sin(2 * np.pi * 2.5 * (t - onset) / fps))[:, None]
    elif action == "grasp":  # lift the grasped tissue a little towards the trocar
        back = _to_world_dir(cam, onset, entry[onset] - cam.target_view[onset])
        tip_w = tip_w + post * back[None] * (8.0 * smoothstep((t - onset) / (0.4 * fps)))[:, None]
    tip = _to_view(cam, tip_w)
    if start == "enter":  # out of view at first, comes in during the pre-action range
        t_in = np.clip(first + rng.uniform(-0.3, 1.0) * fps, 1, onset - 1.6 * fps)
        tip = _pull_out(tip, entry, 1 - smoothstep((t - t_in) / (0.6 * fps)))
    rest = rng.uniform(*REST_OPENING)
    acting = ToolPath(tool, "acting", tip, entry, _opening(tool, action, n, onset, fps, rest),
                      np.full(n, ref * tscale) * cam.zoom / cam.zoom.mean(), target.site)
    # Snap exactly onto the target at onset (the eased path ends there up to rounding).
    acting.tip[onset] = cam.target_view[onset]
    tools.append(acting)

    # Occlusion of the target during the last ~1 s before onset.
    occl_start, ramp, occl = -1, max(int(round(0.3 * fps)), 1), {}
    if occluder:
        occl_start = int(round(onset - rng.uniform(*OCCLUDE_S) * fps))
        occl_start = max(occl_start, first + 1)
        beta = smoothstep((t - (occl_start - ramp)) / ramp)
        r_poly = np.linalg.norm(track - track.mean(axis=1, keepdims=True), axis=2).max(axis=1)
        if occluder == "tool":
            occ = next(tp for tp in tools if tp.role != "acting")
            u = cam.target_view - occ.entry
            u /= np.linalg.norm(u, axis=1, keepdims=True)
            big = occ.scale * 1.7
            lat = np.stack([-u[:, 1], u[:, 0]], 1) * (rng.uniform(-0.25, 0.25) * r_poly)[:, None]
            # the shaft's front end lies over the target (the widest opaque part near the tissue)
            pose = cam.target_view + u * ((TIP_LENGTH[occ.kind] + 5) * big)[:, None] + lat
            occ.tip = occ.tip * (1 - beta[:, None]) + pose * beta[:, None]
            occ.scale = occ.scale * (1 - beta) + big * beta
            occ.role = "occluder"
            tools.remove(occ)
            tools.append(occ)    # drawn last: over the acting tool
        elif occluder == "flap":
            occ = next(tp for tp in tools if tp.kind == "grasper" and tp.role != "acting")
            rf = 2.0 * r_poly + 14 * ref
            a = rng.uniform(0, 2 * np.pi)
            off_dir = np.array([np.cos(a), np.sin(a)])
            rest = rng.uniform(-0.15, 0.15, 2) * r_poly[:, None]
            centre = cam.target_view + rest + off_dir[None] * (2.5 * rf * (1 - beta))[:, None]
            u = occ.entry - centre
            u /= np.linalg.norm(u, axis=1, keepdims=True)
            pose = centre + u * (0.85 * rf)[:, None]
            occ.tip = occ.tip * (1 - beta[:, None]) + pose * beta[:, None]
            occ.opening = occ.opening * (1 - beta) + 0.05 * beta
            occ.role = "occluder"
            tools.remove(occ)
            tools.append(occ)
            k = 20
            ang = np.linspace(0, 2 * np.pi, k, endpoint=False)
            wob = 1 + 0.18 * np.interp(ang, np.linspace(0, 2 * np.pi, 6), np.r_[rng.uniform(-1, 1, 5), 0.0])
            src_u = rng.uniform(0.35, 0.7)
            shape = np.stack([np.cos(ang) * 1.35, np.sin(ang) * 0.85], 1) * wob[:, None] @ rot(rng.uniform(0, np.pi)).T
            occl = {"centre": centre, "radius": rf, "beta": beta, "shape": shape,
                    "source": anat.gb.at(src_u)[0], "spin": rng.uniform(-0.6, 0.6)}
        else:
            occl = {"beta": beta}

    haze = None
    if rng.random() < HAZE_RATE:
        c0 = rng.uniform(0, n)
        haze = rng.uniform(0.15, 0.45) * np.exp(-0.5 * ((t - c0) / (rng.uniform(0.6, 1.5) * fps)) ** 2)
    puff = None
    if tool == "hook":
        puff = 0.6 * smoothstep((t - onset) / (0.3 * fps))
    # Extra blur over the world's base softness: fast camera motion and short defocus episodes.
    speed = np.r_[0, np.linalg.norm(np.diff(cam.target_view, axis=0), axis=1)] / ref
    blur = 0.9 * np.clip((speed - 3.0) / 6.0, 0, 1)
    if rng.random() < DEFOCUS_RATE:
        c0, w0 = rng.uniform(0, n), rng.uniform(0.3, 0.8) * fps
        blur = blur + rng.uniform(0.6, 1.4) * np.exp(-0.5 * ((t - c0) / w0) ** 2)
    blur = np.round(blur * ref * 10) / 10
    return EventPlan(
        pair=pair, target=target, camera=cam, track=track, tools=tools, occluder=occluder,
        occl_start=occl_start, occl_ramp=ramp, occl=occl, haze=haze, puff=puff, blur=blur,
        smokeout=dense, smokeout_frames=dense_frames, rival=rival,
        exposure=rng.uniform(0.86, 1.0), white=tuple(rng.uniform(0.93, 1.0, 3)), noise=rng.uniform(0.6, 1.2),
        acting_start=start,
    )
