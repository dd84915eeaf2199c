"""A streaming safety monitor on the predicted affordance region (docs/design.md 7, the paper's
"early safe stop"), and its demo on a synthetic clip (`affordtissue monitor-demo`).

`SafetyMonitor.update(frame, tip)` takes one RGB frame at a time and, when known, the acting
tool's tip (x, y) in that frame's pixels. It keeps the past frames the model needs (clip.frames
at clip.stride, each resized once on arrival with the decode stage's resize; before the
stream's first frame that frame repeats, as decode pads), re-predicts the region every
`refresh_every` frames (the encoder is the expensive part) and reports per frame:

- `status`: `inside` (the tip is within `margin_px` of the predicted region), `outside`, or
  `unknown` (no tip, no prediction yet, or no pixel of the heatmap reaches `threshold`);
- `distance_px`: from the tip to the region (0 inside it), in the frame's pixels;
- `approach`: over the last `closing_window` frames the tip was `closing` in on the region,
  `not_closing`, or `idle` (moved less than `min_motion_px`), its motion measured relative to
  the region's centroid (a camera pan moves tool and tissue together and is not motion);
- `stop`: the debounced stop signal.

The stop rule. An approaching tool is outside the region until it arrives, and before the final
approach a tool wanders near and far, so "outside" alone cannot be the alarm. A frame *violates*
when the tip is outside the region, within `engage_px` of it (now or a window ago: the tool is
on its final approach or just left the region), moving, and not closing in: its distance fell
by less than `min_closing_px`, or by less than `min_closing_ratio` of the distance it moved
(0.5: it heads more than about 60 degrees off the region). That covers a tip leaving the region
and a tool that veers to neighbouring tissue; it does not flag a tool heading for tissue far
from the region (that needs depth or tissue contact, which 2D video does not give).
Hysteresis: `stop` rises after `trigger_frames` consecutive violating frames and falls after
`clear_frames` consecutive safe frames (inside, or closing in); unknown and idle frames neither
count nor reset. A deviation that starts at frame k (from then on the tip, outside the region
and within engage_px, heads off it as above) is flagged by frame
k + closing_window + trigger_frames - 1 at the latest (`MonitorConfig.detection_delay`), as long
as the prediction keeps a region. `MonitorConfig.for_fps` sets the windows in seconds.

Assumptions: the stream runs at the training videos' frame rate (the stride is in frames);
the tip is the tool's working point (what `synth` calls tip); depth is unknown, so the monitor
judges the 2D path only.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .predict import DEFAULT_THRESHOLD, ClipSpec, PredictError, check_pair, region_contours
from .targets import resize_heatmap

log = logging.getLogger(__name__)

STATUSES = ("inside", "outside", "unknown")
ENGAGE_FRAC = 0.15  # default engage_px as a fraction of the frame diagonal


@dataclass(frozen=True)
class MonitorConfig:
    """Monitor settings (module doc); frames are stream frames."""

    refresh_every: int = 1          # frames between predictions (1: every frame)
    threshold: float = DEFAULT_THRESHOLD  # region = heatmap >= threshold (absolute probability)
    relative: bool = False          # region = heatmap >= threshold x its max (for an uncalibrated model)
    margin_px: float = 0.0          # tolerance band around the region that still counts as inside
    trigger_frames: int = 3         # consecutive violating frames that raise stop
    clear_frames: int = 5           # consecutive safe frames that clear it
    closing_window: int = 5         # frames over which closing in is judged
    min_closing_px: float = 1.0     # distance the tip must gain on the region over the window
    min_closing_ratio: float = 0.5  # ... and that share of the distance it moved (heading cone)
    min_motion_px: float = 1.0      # a tip that moved less over the window is idle
    engage_px: float | None = None  # violations count only this near the region (None: 0.15 x frame diagonal)

    def __post_init__(self):
        for name in ("refresh_every", "trigger_frames", "clear_frames", "closing_window"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"MonitorConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("margin_px", "min_closing_px", "min_closing_ratio", "min_motion_px", "engage_px"):
            if getattr(self, name) is not None and float(getattr(self, name)) < 0:
                raise ValueError(f"MonitorConfig.{name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def for_fps(cls, fps: float, **overrides) -> "MonitorConfig":
        """Windows in seconds rather than frames: closing over 0.2 s, stop after 0.12 s of
        violations, cleared after 0.2 s of safe frames (each at least 2 frames); 25 fps gives
        the defaults."""
        f = float(fps)
        base = {"closing_window": max(2, round(0.2 * f)), "trigger_frames": max(2, round(0.12 * f)),
                "clear_frames": max(2, round(0.2 * f))}
        return cls(**{**base, **overrides})

    @property
    def detection_delay(self) -> int:
        """Frames after a deviation starts by which `stop` is raised at the latest (module doc)."""
        return self.closing_window + self.trigger_frames - 1


@dataclass
class MonitorState:
    """What the monitor says about one frame."""

    frame: int                      # stream frame number (0 for the first update)
    status: str                     # inside | outside | unknown
    distance_px: float | None       # tip to region, 0 inside; None when unknown
    approach: str | None            # closing | not_closing | idle | None (too little tip history)
    violation: bool                 # this frame counts towards a stop
    stop: bool                      # the debounced stop signal
    refreshed: bool                 # a new prediction was made on this frame
    prediction_age: int | None      # frames since the prediction in use was made
    reason: str = ""                # why the status is unknown, or what raised / cleared stop
    timings: dict = field(default_factory=dict)  # seconds: resize, encoder, decoder, region, total

    def as_dict(self) -> dict:
        return asdict(self)


def _tip(tip) -> tuple[float, float] | None:
    if tip is None:
        return None
    try:
        x, y = (float(v) for v in tip)
    except (TypeError, ValueError):
        raise PredictError(f"tip must be (x, y) pixels or None, got {tip!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        return None
    return x, y


class Region:
    """The thresholded heatmap's outer contours, their centroid, and point distances."""

    def __init__(self, heatmap: np.ndarray, threshold: float):
        self.heatmap = heatmap
        self.contours = region_contours(heatmap, threshold)
        m = cv2.moments((heatmap >= threshold).astype(np.uint8), binaryImage=True)
        # The mask centroid (continuous px): tip motion is measured relative to it, so a camera
        # pan that moves tool and tissue together is not motion.
        self.anchor = (m["m10"] / m["m00"] + 0.5, m["m01"] / m["m00"] + 0.5) if m["m00"] else None

    def __bool__(self) -> bool:
        return bool(self.contours)

    def distance(self, xy) -> float:
        """Distance (px) from a point (x, y, continuous coordinates) to the region; 0 inside."""
        # Contours are in pixel-index coordinates; a continuous point sits 0.5 px further on.
        p = (float(xy[0]) - 0.5, float(xy[1]) - 0.5)
        best = math.inf
        for c in self.contours:
            d = cv2.pointPolygonTest(c, p, True)  # > 0 inside, < 0 outside
            if d >= 0:
                return 0.0
            best = min(best, -d)
        return best


class SafetyMonitor:
    """Streaming early-stop monitor: feed frames (and tips) one at a time with `update`."""

    def __init__(self, predictor, tool: str, action: str, config: MonitorConfig | None = None, **overrides):
        check_pair(tool, action)
        self.predictor, self.tool, self.action = predictor, tool, action
        cfg = config or MonitorConfig()
        self.config = MonitorConfig(**{**asdict(cfg), **overrides}) if overrides else cfg
        clip = predictor.clip
        self._span, self._frames, self._stride = clip.span, clip.frames, clip.stride
        self.reset()

    def reset(self) -> None:
        """Forget the stream: buffer, prediction, tip history and stop state."""
        self.n = 0
        self.size: tuple | None = None
        self._small: deque = deque(maxlen=self._span)  # resized frames, newest last
        self._tips: deque = deque(maxlen=self.config.closing_window + 1)
        self.heatmap: np.ndarray | None = None
        self.region: Region | None = None
        self.level = self.config.threshold  # the region's heatmap level (threshold x max when relative)
        self._predicted_at: int | None = None
        self._violations = self._safe = 0
        self.stop = False

    def _context(self) -> np.ndarray:
        """(F, h, w, 3): the buffered frames at the trained stride ending now, the stream's first
        frame standing in for frames before it (decode.context_indices' padding)."""
        last = len(self._small) - 1
        idx = [max(last - k * self._stride, 0) for k in range(self._frames - 1, -1, -1)]
        return np.stack([self._small[i] for i in idx])

    def _refresh(self, timings: dict) -> None:
        probs = self.predictor.predict_clips(self._context()[None], self.tool, self.action)[0]
        t = getattr(self.predictor, "timings", None)
        timings["encoder"] = getattr(t, "encoder_s", 0.0)
        timings["decoder"] = getattr(t, "decoder_s", 0.0)
        t0 = time.perf_counter()
        self.heatmap = resize_heatmap(probs, *self.size)
        self.level = self.config.threshold * (float(self.heatmap.max()) if self.config.relative else 1.0)
        self.region = Region(self.heatmap, self.level)
        timings["region"] = time.perf_counter() - t0
        self._predicted_at = self.n

    def update(self, frame: np.ndarray, tip=None) -> MonitorState:
        """Add the next frame (H, W, 3) uint8 RGB and the tip (x, y) px or None; the frame's state."""
        t_start = time.perf_counter()
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise PredictError(f"frame {self.n}: expected (H, W, 3) uint8 RGB, got {frame.shape} {frame.dtype}")
        if self.size is None:
            self.size = frame.shape[:2]
            e = self.config.engage_px
            self.engage_px = float(e) if e is not None else ENGAGE_FRAC * math.hypot(*self.size)
        elif frame.shape[:2] != self.size:
            raise PredictError(f"frame {self.n}: size {frame.shape[1]}x{frame.shape[0]} (WxH) differs from the "
                               f"stream's first frame {self.size[1]}x{self.size[0]}; call reset() for a new stream")
        cfg = self.config
        timings = {}
        t0 = time.perf_counter()
        self._small.append(self.predictor.resize(frame[None])[0])
        timings["resize"] = time.perf_counter() - t0
        refreshed = self.n % cfg.refresh_every == 0
        if refreshed:
            self._refresh(timings)
        xy = _tip(tip)
        status, dist, approach, reason, now, near = "unknown", None, None, "", None, False
        if self.region is None:
            reason = "no prediction yet"
        elif not self.region:
            reason = f"no region: heatmap peak {float(self.heatmap.max()):.3f} < threshold {cfg.threshold:g}"
        elif xy is None:
            reason = "no tip"
        else:
            dist = self.region.distance(xy)
            status = "inside" if dist <= cfg.margin_px else "outside"
            a = self.region.anchor
            now = (xy[0] - a[0], xy[1] - a[1], dist)  # tip relative to the region, and its distance
            past = self._tips[0] if len(self._tips) == self._tips.maxlen else None
            if past is not None:
                moved = math.hypot(now[0] - past[0], now[1] - past[1])
                gained = past[2] - dist
                closing = gained >= max(cfg.min_closing_px, cfg.min_closing_ratio * moved)
                approach = "idle" if moved < cfg.min_motion_px else "closing" if closing else "not_closing"
                near = min(past[2], dist) <= self.engage_px
        self._tips.append(now)
        violation = status == "outside" and approach == "not_closing" and (near or self.stop)
        safe = status == "inside" or (status == "outside" and approach == "closing")
        if violation:
            self._violations, self._safe = self._violations + 1, 0
            if not self.stop and self._violations >= cfg.trigger_frames:
                self.stop = True
                reason = (f"stop: tip {dist:.1f} px outside the region and not closing in for "
                          f"{self._violations} frames")
        elif safe:
            self._safe, self._violations = self._safe + 1, 0
            if self.stop and self._safe >= cfg.clear_frames:
                self.stop = False
                reason = f"stop cleared after {self._safe} safe frames"
        timings["total"] = time.perf_counter() - t_start
        state = MonitorState(
            frame=self.n, status=status, distance_px=None if dist is None else float(dist), approach=approach,
            violation=violation, stop=self.stop, refreshed=refreshed,
            prediction_age=None if self._predicted_at is None else self.n - self._predicted_at,
            reason=reason, timings=timings)
        self.n += 1
        return state


# ---------------------------------------------------------------------------------------------
# The demo: a synthetic clip where the acting tool veers off to the wrong tissue


# Tissue the acting tool may veer to instead of its target, per target site, most alarming first.
WRONG_SITES = {
    "front": ("artery", "duct", "infundibulum", "fat"),
    "fat": ("artery", "duct", "front"),
    "band": ("fundus", "front", "duct"),
    "fundus": ("front", "band", "infundibulum"),
    "infundibulum": ("duct", "artery", "front"),
    "duct": ("artery", "fat", "infundibulum"),
    "artery": ("duct", "fat", "front"),
}


@dataclass
class DemoClip:
    """One rendered demo clip and what the script did in it (frames are video frame indices)."""

    name: str                  # clean | deviant
    video: str
    tips: np.ndarray           # (n, 2) acting tool tip per frame, view px
    track: np.ndarray          # (n, 4, 2) target polygon per frame, view px
    contact: int               # frame the tip reaches tissue: the target (clean) or the wrong site
    deviation_start: int | None  # first frame of the scripted veer (deviant only)
    wrong: np.ndarray | None   # (n, 2) the wrong site per frame (deviant only)
    wrong_site: str = ""


def make_demo_clips(synth_cfg, out_dir, pair: int = 0, case: int = 1000, engage_px: float | None = None,
                    travel_s: float = 1.2, tail_s: float = 0.5, sigma_scale: float = 0.5,
                    sigma_min_px: float = 4.0) -> tuple[DemoClip, DemoClip, dict]:
    """Render two clips of one unseen synthetic case (`case` beyond the dataset's) and event.

    clean: the synthetic benchmark's own acting-tool path, reaching the target at onset.
    deviant: the same until the tip first comes within 0.8 x `engage_px` (0.15 x frame diagonal
    by default, the monitor's default) of the target region (the training target's Gaussian,
    `sigma_*` as targets, >= 0.5), then it veers to an adjacent structure of WRONG_SITES,
    reaching it `travel_s` later ("contact"). Everything else (camera, anatomy,
    other instruments, noise) is identical. Returns (clean, deviant, info).
    """
    import copy

    from .synth.anatomy import draw_clips, make_anatomy, render_world, site_point
    from .synth.dataset import case_rng, timing
    from .synth.render import noise_bank, render_event, world_rgba, world_scale
    from .synth.scene import apply, inside_view, plan_event, smoothstep
    from .targets import polygon_heatmap

    W, H, fps = int(synth_cfg.width), int(synth_cfg.height), float(synth_cfg.fps)
    _, first, onset = timing(synth_cfg)
    engage = ENGAGE_FRAC * math.hypot(W, H) if engage_px is None else float(engage_px)
    travel = max(int(round(travel_s * fps)), 2)
    n = onset + travel + int(round(tail_s * fps)) + 1  # room for the veer to land after onset
    out_dir = Path(out_dir)
    for attempt in range(20):  # a case where the tool reaches the engage zone and a wrong site is in view
        c = case + attempt
        crng = case_rng(synth_cfg.seed, c)
        anat = make_anatomy(crng)
        world, spec = render_world(anat, crng)
        erng = np.random.default_rng([synth_cfg.seed, c, 1])
        plan = plan_event(anat, pair, "", erng, n, first, onset, fps, W, H)
        tip = plan.acting.tip.astype(np.float64)
        centre = plan.track.mean(axis=1)
        radius = np.linalg.norm(plan.track - centre[:, None], axis=2).max(axis=1)
        k = next((t for t in range(first, onset) if Region(polygon_heatmap(
            plan.track[t], H, W, sigma_scale, sigma_min_px), DEFAULT_THRESHOLD).distance(tip[t]) <= 0.8 * engage), None)
        if k is None or k + travel >= n:
            continue
        srng = np.random.default_rng([synth_cfg.seed, c, 7])
        for site in WRONG_SITES[plan.target.site]:
            for _ in range(6):
                p_w, _ = site_point(anat, site, srng)
                wrong = apply(plan.camera.M, p_w[None])[:, 0]          # (n, 2) view px
                d = np.linalg.norm(wrong[k + travel] - centre[k + travel])
                ok = inside_view(wrong[k:], W, H, plan.camera.radius, 4.0).all()
                if ok and 1.5 * radius[k] + 0.04 * W < d < 0.35 * W:
                    break
            else:
                continue
            break
        else:
            continue
        break
    else:
        raise RuntimeError(f"no demo case found in cases {case}..{case + 19} of pair {pair}")
    # The veer in world coordinates (the tool moves over the tissue, the camera keeps moving).
    M = plan.camera.M
    A = np.linalg.inv(M[k, :, :2])
    tip_w_k = A @ (tip[k] - M[k, :, 2])
    s = smoothstep((np.arange(n) - k) / travel)[:, None]
    path_w = tip_w_k[None] * (1 - s) + p_w[None] * s
    veer = np.einsum("nij,nj->ni", M[:, :, :2], path_w) + M[:, :, 2]
    dev_tips = tip.copy()
    dev_tips[k:] = veer[k:]
    deviant_plan = copy.deepcopy(plan)
    deviant_plan.acting.tip[:] = dev_tips
    if deviant_plan.puff is not None:
        deviant_plan.puff = deviant_plan.puff * 0  # no cautery smoke at a wrong site that never fires

    ws = world_scale(W)
    world4 = world_rgba(draw_clips(world, plan.target.clips) if plan.target.clips else world, spec, ws)
    noise = noise_bank(np.random.default_rng([synth_cfg.seed, 0x5E5]), H, W)
    render_rng = np.random.default_rng([synth_cfg.seed, c, 2])
    clips = []
    for name, pl, tips_, contact in (("clean", plan, tip, onset), ("deviant", deviant_plan, dev_tips, k + travel)):
        video = out_dir / f"{name}_input.mp4"
        render_event(video, world4, pl, W, H, fps, noise, copy.deepcopy(render_rng), ws)
        clips.append(DemoClip(name, str(video), tips_, plan.track.astype(np.float64), contact,
                              k if name == "deviant" else None, wrong if name == "deviant" else None,
                              site if name == "deviant" else ""))
    info = {"case": c, "pair": pair, "target_site": plan.target.site, "wrong_site": site, "frames": n,
            "first_frame": first, "onset_frame": onset, "fps": fps, "size": [H, W], "engage_px": round(engage, 2),
            "deviation_start": k, "deviant_contact": k + travel, "clean_contact": onset}
    return clips[0], clips[1], info


_DEMO_CLIP = ClipSpec(2, 1, (8, 8))  # TruthRegion's buffer when no checkpoint is loaded


class TruthRegion:
    """Predictor stand-in whose 'prediction' is the target heatmap of the ground-truth polygon
    (targets.polygon_heatmap, as training builds it): separates the monitor's logic from the
    model's accuracy. It follows the stream by counting `resize` calls (one per update)."""

    def __init__(self, track: np.ndarray, size, clip, sigma_scale: float = 0.5, sigma_min_px: float = 4.0):
        self.track, self.size, self.clip = track, tuple(size), clip
        self.sigma_scale, self.sigma_min_px = sigma_scale, sigma_min_px
        self.t = -1

    def resize(self, frames):
        self.t += 1
        return np.zeros((len(frames), *self.clip.size, 3), np.uint8)

    def predict_clips(self, clips, tool, action):
        from .targets import polygon_heatmap

        poly = self.track[min(self.t, len(self.track) - 1)]
        return polygon_heatmap(poly, *self.size, self.sigma_scale, self.sigma_min_px)[None]


def draw_monitor(frame: np.ndarray, heatmap: np.ndarray | None, state: MonitorState, tip, threshold: float,
                 wrong=None) -> np.ndarray:
    """The frame with the predicted heatmap and region, the tip, the wrong site and the verdict."""
    from .figures import overlay

    img = overlay(frame, heatmap if heatmap is not None else np.zeros(frame.shape[:2], np.float32),
                  threshold=threshold, alpha=0.45)
    r = max(2, round(max(img.shape[:2]) / 100))
    if wrong is not None:
        w = tuple(int(round(v)) for v in wrong)
        cv2.drawMarker(img, w, (255, 60, 60), cv2.MARKER_TILTED_CROSS, 3 * r, max(1, r // 2))
    colour = {"inside": (60, 230, 60), "outside": (255, 210, 0), "unknown": (160, 160, 160)}[state.status]
    if tip is not None:
        cv2.circle(img, tuple(int(round(v)) for v in tip), r, colour, -1, cv2.LINE_AA)
    text = state.status if state.distance_px is None else f"{state.status} {state.distance_px:.0f}px"
    scale = img.shape[0] / 320
    cv2.putText(img, text, (4, int(18 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, colour, 1, cv2.LINE_AA)
    if state.stop:
        h, w = img.shape[:2]
        cv2.rectangle(img, (0, 0), (w - 1, h - 1), (255, 0, 0), max(2, r))
        cv2.putText(img, "STOP", (w - int(70 * scale) - 4, int(24 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX,
                    0.9 * scale, (255, 0, 0), 2, cv2.LINE_AA)
    return img


def run_clip(monitor: SafetyMonitor, clip: DemoClip, writer=None, wrong_marker: bool = True) -> list[MonitorState]:
    """Feed a demo clip to the monitor frame by frame with its known tips; optionally draw it."""
    from .predict import iter_source
    from .video_io import FrameSource

    states = []
    with FrameSource.open(clip.video) as src:
        for i, frame in iter_source(src, len(clip.tips) - 1):
            s = monitor.update(frame, clip.tips[i])
            states.append(s)
            if writer is not None:
                wrong = clip.wrong[i] if (wrong_marker and clip.wrong is not None) else None
                img = draw_monitor(frame, monitor.heatmap, s, clip.tips[i], monitor.level, wrong)
                writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return states


def summarize_clip(clip: DemoClip, states: list[MonitorState], first_frame: int) -> dict:
    """When the stop fired relative to the veer and to contact; statuses over the pre-contact frames."""
    stops = [s.frame for s in states if s.stop and s.frame >= first_frame]
    fired = stops[0] if stops else None
    before = states[first_frame:clip.contact + 1]
    out = {"contact_frame": clip.contact, "first_stop_frame": fired,
           "stop_frames": len(stops),
           "status_counts": {k: sum(s.status == k for s in before) for k in STATUSES}}
    if fired is not None:
        out["frames_before_contact"] = clip.contact - fired
    if clip.deviation_start is not None:
        out["deviation_start"] = clip.deviation_start
        out["wrong_site"] = clip.wrong_site
        if fired is not None:
            out["frames_after_deviation"] = fired - clip.deviation_start
    return out


def monitor_demo(checkpoint, synth_cfg, out, *, pair: str = "dissect-hook", case: int = 1000,
                 regions=("model", "truth"), config: MonitorConfig | None = None, device="cpu",
                 overwrite: bool = False) -> dict:
    """Render the demo clips, run the monitor on them with the model's region and/or the true
    one, and write overlays (`<region>_<clip>.mp4`), per-frame states (`timeline.csv`) and
    `summary.json` into folder `out` (built beside it, renamed into place when complete)."""
    import csv
    import json
    import shutil
    import tempfile

    from .constants import PAIR_NAMES
    from .predict import AffordancePredictor, _move_into_place

    if pair not in PAIR_NAMES:
        raise PredictError(f"unknown pair {pair!r}; valid pairs (action-tool): {', '.join(PAIR_NAMES)}")
    action, tool = pair.split("-")
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
    predictor = AffordancePredictor.from_checkpoint(checkpoint, device) if "model" in regions else None
    fps = float(synth_cfg.fps)
    cfg = config or MonitorConfig.for_fps(fps)
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".partial"))
    try:
        targets = ((predictor.meta.get("samples") or {}).get("targets") if predictor else None) or {}
        sigma = (targets.get("sigma_scale", 0.5), targets.get("sigma_min_px", 4.0))
        clean, deviant, info = make_demo_clips(synth_cfg, work, PAIR_NAMES.index(pair), case, cfg.engage_px,
                                               sigma_scale=sigma[0], sigma_min_px=sigma[1])
        summary = {"scenario": info, "pair": pair, "monitor": asdict(cfg), "checkpoint": str(checkpoint),
                   "detection_delay_frames": cfg.detection_delay, "results": {}}
        rows = []
        for region in regions:
            summary["results"][region] = {}
            for clip in (clean, deviant):
                if region == "model":
                    source = predictor
                else:
                    source = TruthRegion(clip.track, info["size"], predictor.clip if predictor else _DEMO_CLIP, *sigma)
                monitor = SafetyMonitor(source, tool, action, cfg)
                writer = cv2.VideoWriter(str(work / f"{region}_{clip.name}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                                         fps, (info["size"][1], info["size"][0]))
                try:
                    states = run_clip(monitor, clip, writer)
                finally:
                    writer.release()
                res = summarize_clip(clip, states, info["first_frame"])
                if region == "model":
                    heat = [s for s in states if s.refreshed]
                    res["encoder_ms_per_prediction"] = round(1000 * float(np.mean([s.timings.get("encoder", 0) for s in heat])), 2)
                    res["decoder_ms_per_prediction"] = round(1000 * float(np.mean([s.timings.get("decoder", 0) for s in heat])), 2)
                summary["results"][region][clip.name] = res
                for s in states:
                    rows.append({"region": region, "clip": clip.name, "frame": s.frame, "status": s.status,
                                 "distance_px": "" if s.distance_px is None else round(s.distance_px, 2),
                                 "approach": s.approach or "", "violation": int(s.violation), "stop": int(s.stop),
                                 "refreshed": int(s.refreshed), "reason": s.reason})
                log.info("monitor demo, %s region, %s clip: %s", region, clip.name, res)
        with open(work / "timeline.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
            w.writeheader()
            w.writerows(rows)
        (work / "summary.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
        for name in ("clean_input.mp4", "deviant_input.mp4"):
            (work / name).unlink()  # the overlays show the same frames
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(work, 0o777 & ~umask)
        _move_into_place(work, out)
        return summary
    finally:
        if work.exists():
            shutil.rmtree(work, ignore_errors=True)


def add_monitor_demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default="models/full/model.safetensors", help="trained decoder")
    p.add_argument("--params", default="params.yaml", help="params file (reads synth: frame size, fps, timing)")
    p.add_argument("--out", default="reports/monitor_demo", help="output folder")
    p.add_argument("--pair", default="dissect-hook", help="tool-action pair as action-tool")
    p.add_argument("--case", type=int, default=1000, help="synthetic case number (beyond the dataset's: unseen)")
    p.add_argument("--region", choices=("model", "truth", "both"), default="both",
                   help="the model's predicted region, the ground-truth target region, or both")
    p.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD)
    p.add_argument("--relative", action="store_true", help="region = heatmap >= threshold x its max")
    p.add_argument("--refresh-every", type=int, default=1, help="frames between predictions")
    p.add_argument("--trigger-frames", type=int, help="default: 0.12 s of frames (>= 2)")
    p.add_argument("--clear-frames", type=int, help="default: 0.2 s of frames (>= 2)")
    p.add_argument("--engage-px", type=float, help="default: 0.15 x the frame diagonal")
    p.add_argument("--device", default="auto")
    p.add_argument("--overwrite", action="store_true")


def run_monitor_demo(args) -> int:
    import json
    import sys

    from .config import load_params, resolve_device, section
    from .predict import CheckpointMismatch
    from .video_io import VideoReadError

    synth_cfg = section(load_params(args.params), "synth")
    over = {k: v for k, v in {"threshold": args.threshold, "refresh_every": args.refresh_every,
                              "trigger_frames": args.trigger_frames, "clear_frames": args.clear_frames,
                              "engage_px": args.engage_px, "relative": args.relative or None}.items() if v is not None}
    regions = ("model", "truth") if args.region == "both" else (args.region,)
    try:
        summary = monitor_demo(args.checkpoint, synth_cfg, args.out, pair=args.pair, case=args.case, regions=regions,
                               config=MonitorConfig.for_fps(synth_cfg.fps, **over),
                               device=resolve_device(args.device), overwrite=args.overwrite)
    except (PredictError, CheckpointMismatch, VideoReadError, FileNotFoundError, FileExistsError) as e:
        print(f"affordtissue monitor-demo: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary["results"], indent=1))
    return 0
