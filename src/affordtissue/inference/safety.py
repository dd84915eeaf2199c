"""A streaming safety monitor on the predicted affordance region (docs/design.md 7, the paper's
"early safe stop"). Its demo on a synthetic clip is `synth.monitor_demo` (`affordtissue monitor-demo`).

`SafetyMonitor.update(frame, tip)` takes one RGB frame at a time and, when known, the acting
tool's tip (x, y) in that frame's pixels. It keeps the past frames the model needs (clip.frames
at clip.stride, each resized once on arrival with the decode stage's resize; before the
stream's first frame that frame repeats, as decode pads), re-predicts the region every
`refresh_every` frames (the encoder is the expensive part) and reports per frame:

- `status`: `inside` (the tip is within `margin_px` plus `margin_frac` x the frame diagonal of
  the predicted region), `outside`, or
  `unknown` (no tip, no prediction yet, or an empty region);
- `distance_px`: from the tip to the region (0 inside it), in the frame's pixels;
- `approach`: over the last `closing_window` frames the tip was `closing` in on the region,
  `not_closing`, or `idle` (moved less than `min_motion_px` in the frame, or relative to the
  region: a camera pan moves tool and tissue together and is not motion);
- `stop`: the debounced stop signal.

The stable region. Consecutive predictions jitter (the model sees each frame anew), and a
region that jumps makes a still tip look as if it moved. The monitor therefore acts on a map
smoothed over the stream: an exponential moving average of the predictions with a time constant
of `smooth_frames` stream frames (1: the latest prediction alone), thresholded with the
checkpoint's region rule. `heatmap` is the latest prediction, `stable` the smoothed map whose
region `region` is.

The stop rule. An approaching tool is outside the region until it arrives, and before the final
approach a tool wanders near and far, so "outside" alone cannot be the alarm. A frame *violates*
when the tip is outside the region, within `engage_px` of it (now or a window ago: the tool is
on its final approach or just left the region), moving, and not closing in. Both distances are
measured against the current stable region (the tip a window ago placed relative to the region's
centroid then, so the region's own drift is not the tool's): its distance fell by less than
`min_closing_px`, or by less than `min_closing_ratio` of the distance it moved relative to the
region (0.5: it heads more than about 60 degrees off the region). A tip that did not move in the
frame is idle and never violates, whatever the region does. That covers a tip leaving the region
and a tool that veers to neighbouring tissue; it does not flag a tool heading for tissue far
from the region (that needs depth or tissue contact, which 2D video does not give).
Hysteresis: `stop` rises after `trigger_frames` consecutive violating frames and falls after
`clear_frames` consecutive safe frames (inside, or closing in); unknown and idle frames neither
count nor reset. A deviation that starts at frame k (from then on the tip, outside the region
and within engage_px, heads off it as above) is flagged by frame
k + closing_window + trigger_frames - 1 at the latest (`MonitorConfig.detection_delay`), as long
as the prediction keeps a region. `MonitorConfig.for_fps` sets the windows in seconds.

The region is the one the checkpoint's metrics scored: the predictor's `region` rule
(`regions.RegionRule`, recorded in the checkpoint from `eval.threshold` / `eval.threshold_mode`),
unless `MonitorConfig.threshold` / `threshold_mode` override it.

Assumptions: the stream runs at the training videos' frame rate unless `fps` says otherwise (the
checkpoint records the training rate; the context then covers the trained time span); the tip
is the tool's working point (what `synth` calls tip); depth is unknown, so the monitor judges
the 2D path only.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from affordtissue.data.regions import RegionRule, region_contours
from affordtissue.data.targets import resize_heatmap
from affordtissue.inference.predictor import PredictError, check_pair

log = logging.getLogger(__name__)

STATUSES = ("inside", "outside", "unknown")
ENGAGE_FRAC = 0.15  # default engage_px as a fraction of the frame diagonal
# for_fps's margin_frac, trigger time and heading cone: chosen together on the validation events
# and the veering clips of another unseen case, never the test split (benchmarks/monitor_margin.py;
# docs/safety-monitor.md).
MARGIN_FRAC = 0.01
TRIGGER_S = 0.24
CLOSING_RATIO = 0.0


@dataclass(frozen=True)
class MonitorConfig:
    """Monitor settings (module doc); frames are stream frames."""

    refresh_every: int = 1          # frames between predictions (1: every frame)
    threshold: float | None = None  # region threshold (None: the predictor's region rule)
    threshold_mode: str | None = None  # relative | absolute (None: the predictor's region rule)
    margin_px: float = 0.0          # tolerance band around the region that still counts as inside
    margin_frac: float = 0.0        # ... plus this fraction of the frame diagonal
    trigger_frames: int = 3         # consecutive violating frames that raise stop
    clear_frames: int = 5           # consecutive safe frames that clear it
    closing_window: int = 5         # frames over which closing in is judged
    min_closing_px: float = 1.0     # distance the tip must gain on the region over the window
    min_closing_ratio: float = 0.5  # ... and that share of the distance it moved (heading cone)
    min_motion_px: float = 1.0      # a tip that moved less over the window is idle
    engage_px: float | None = None  # violations count only this near the region (None: 0.15 x frame diagonal)
    smooth_frames: float = 1.0      # time constant of the predictions' moving average, frames (1: none)
    track_tissue: bool = True       # follow the tissue's motion (TissueMotion); False: it is taken as still

    def __post_init__(self):
        for name in ("refresh_every", "trigger_frames", "clear_frames", "closing_window"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"MonitorConfig.{name} must be >= 1, got {getattr(self, name)}")
        if float(self.smooth_frames) < 1:
            raise ValueError(f"MonitorConfig.smooth_frames must be >= 1, got {self.smooth_frames}")
        for name in ("margin_px", "margin_frac", "min_closing_px", "min_closing_ratio", "min_motion_px", "engage_px"):
            if getattr(self, name) is not None and float(getattr(self, name)) < 0:
                raise ValueError(f"MonitorConfig.{name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def for_fps(cls, fps: float, **overrides) -> "MonitorConfig":
        """Windows in seconds rather than frames: closing over 0.2 s, stop after TRIGGER_S of
        violations, cleared after 0.2 s of safe frames (each at least 2 frames), predictions
        smoothed over 0.8 s, the MARGIN_FRAC tolerance and the CLOSING_RATIO heading cone (0: none;
        gaining min_closing_px on the region over the window is closing in, whatever the heading)."""
        f = float(fps)
        base = {"closing_window": max(2, round(0.2 * f)), "trigger_frames": max(2, round(TRIGGER_S * f)),
                "clear_frames": max(2, round(0.2 * f)), "smooth_frames": max(1.0, 0.8 * f),
                "margin_frac": MARGIN_FRAC, "min_closing_ratio": CLOSING_RATIO}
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

    def __init__(self, heatmap: np.ndarray, rule: RegionRule):
        self.heatmap = heatmap
        self.contours = region_contours(heatmap, rule)
        m = cv2.moments(rule.mask(heatmap).astype(np.uint8), binaryImage=True)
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


class TissueMotion:
    """The tissue's cumulative shift (px) at the region since the stream's first frame. Frame to
    frame: corners away from the tool's tip, tracked by sparse optical flow (Lucas-Kanade), a
    similarity transform fitted to them with RANSAC (the tissue fills most of the view, the
    instruments are outliers), evaluated at the region's centre. A camera pan or breathing moves
    the tissue and a tool that rests on it together; the monitor judges the tool's motion relative
    to the tissue."""

    WORK_WIDTH = 480   # px: larger frames are downsampled to this width first
    MIN_POINTS = 8     # fewer tracked corners or inliers: the frame's shift counts as 0

    def __init__(self):
        self.prev, self.offset = None, np.zeros(2)

    def update(self, frame: np.ndarray, centre, tip) -> np.ndarray:
        H, W = frame.shape[:2]
        sc = min(1.0, self.WORK_WIDTH / W)
        g = cv2.cvtColor(frame if sc == 1.0 else cv2.resize(frame, (round(W * sc), round(H * sc)),
                                                            interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
        prev, self.prev = self.prev, g
        if prev is None:
            return self.offset.copy()
        diag = math.hypot(*g.shape)
        mask = np.full_like(g, 255)
        if tip is not None:
            cv2.circle(mask, (int(tip[0] * sc), int(tip[1] * sc)), int(0.06 * diag), 0, -1)
        p0 = cv2.goodFeaturesToTrack(prev, 200, 0.01, max(3, int(0.016 * diag)), mask=mask)
        if p0 is None or len(p0) < self.MIN_POINTS:
            return self.offset.copy()
        p1, ok, _ = cv2.calcOpticalFlowPyrLK(prev, g, p0, None, winSize=(15, 15), maxLevel=2)
        ok = ok[:, 0] == 1
        if ok.sum() < self.MIN_POINTS:
            return self.offset.copy()
        A, inliers = cv2.estimateAffinePartial2D(p0[ok, 0], p1[ok, 0], method=cv2.RANSAC, ransacReprojThreshold=1.0)
        if A is None or int(inliers.sum()) < self.MIN_POINTS:
            return self.offset.copy()
        c = np.array([W / 2, H / 2] if centre is None else centre, np.float64) * sc
        self.offset += (A @ np.array([c[0], c[1], 1.0]) - c) / sc
        return self.offset.copy()


def monitor_rule(cfg: MonitorConfig, predictor_rule: RegionRule | None) -> RegionRule:
    """The region rule the monitor acts on: the predictor's, with the config's overrides."""
    if predictor_rule is None and (cfg.threshold is None or cfg.threshold_mode is None):
        raise ValueError("the predictor has no region rule (a checkpoint records one): set "
                         "MonitorConfig.threshold and threshold_mode")
    return RegionRule(cfg.threshold if cfg.threshold is not None else predictor_rule.threshold,
                      cfg.threshold_mode or predictor_rule.mode)


class SafetyMonitor:
    """Streaming early-stop monitor: feed frames (and tips) one at a time with `update`."""

    def __init__(self, predictor, tool: str, action: str, config: MonitorConfig | None = None,
                 fps: float | None = None, **overrides):
        """fps: the stream's frame rate when it is not the checkpoint's training rate (the context
        then takes the frames that cover the trained time span)."""
        check_pair(tool, action)
        self.predictor, self.tool, self.action, self.fps = predictor, tool, action, fps
        cfg = config or MonitorConfig()
        self.config = MonitorConfig(**{**asdict(cfg), **overrides}) if overrides else cfg
        self._span = predictor.clip.span_at(fps)
        self.rule = monitor_rule(self.config, getattr(predictor, "region", None))
        self.reset()

    def reset(self) -> None:
        """Forget the stream: buffer, prediction, tip history and stop state."""
        self.n = 0
        self.size: tuple | None = None
        self._small: deque = deque(maxlen=self._span)  # resized frames, newest last
        self._tips: deque = deque(maxlen=self.config.closing_window + 1)
        self.heatmap: np.ndarray | None = None  # the latest prediction
        self.stable: np.ndarray | None = None   # the predictions' moving average: the region's map
        self.region: Region | None = None
        self.level = self.rule.threshold  # the region's heatmap level (threshold x max when relative)
        self._predicted_at: int | None = None
        self._violations = self._safe = 0
        self.stop = False
        self._motion = TissueMotion()
        self.pan = np.zeros(2)       # the tissue's shift since the first frame (TissueMotion)
        self._pan_region = np.zeros(2)  # ... when the region was made

    def _context(self) -> np.ndarray:
        """(F, h, w, 3): the buffered frames of the trained context ending now (at the trained
        stride, or the trained time span when the stream runs at another rate), the stream's first
        frame standing in for frames before it (sampling.context_indices' padding)."""
        now, buffered = self.n, len(self._small)
        idx = self.predictor.clip.indices(now, 0, self.fps)
        return np.stack([self._small[j - (now - buffered + 1)] for j in idx])

    def _refresh(self, timings: dict) -> None:
        probs = self.predictor.predict_clips(self._context()[None], self.tool, self.action)[0]
        t = getattr(self.predictor, "timings", None)
        timings["encoder"] = getattr(t, "encoder_s", 0.0)
        timings["decoder"] = getattr(t, "decoder_s", 0.0)
        t0 = time.perf_counter()
        self.heatmap = resize_heatmap(probs, *self.size)
        if self.stable is None:
            self.stable = self.heatmap.copy()
        else:  # exponential moving average with a time constant of smooth_frames stream frames,
            # the old average moved with the tissue first
            dx, dy = self.pan - self._pan_region
            if dx or dy:
                self.stable = cv2.warpAffine(self.stable, np.float32([[1, 0, dx], [0, 1, dy]]),
                                             self.stable.shape[::-1], flags=cv2.INTER_LINEAR,
                                             borderMode=cv2.BORDER_REPLICATE)
            a = 1.0 - math.exp(-self.config.refresh_every / float(self.config.smooth_frames))
            self.stable += a * (self.heatmap - self.stable)
        self._pan_region = self.pan.copy()
        self.level = self.rule.level(self.stable)
        self.region = Region(self.stable, self.rule)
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
            self.margin_px = float(self.config.margin_px) + float(self.config.margin_frac) * math.hypot(*self.size)
        elif frame.shape[:2] != self.size:
            raise PredictError(f"frame {self.n}: size {frame.shape[1]}x{frame.shape[0]} (WxH) differs from the "
                               f"stream's first frame {self.size[1]}x{self.size[0]}; call reset() for a new stream")
        cfg = self.config
        timings = {}
        t0 = time.perf_counter()
        self._small.append(self.predictor.resize(frame[None])[0])
        timings["resize"] = time.perf_counter() - t0
        xy = _tip(tip)
        if cfg.track_tissue:
            t0 = time.perf_counter()
            shift = self.pan - self._pan_region
            centre = None if self.region is None or self.region.anchor is None else \
                (self.region.anchor[0] + shift[0], self.region.anchor[1] + shift[1])
            self.pan = self._motion.update(frame, centre, xy)
            timings["tissue"] = time.perf_counter() - t0
        refreshed = self.n % cfg.refresh_every == 0
        if refreshed:
            self._refresh(timings)
        status, dist, approach, reason, now, near = "unknown", None, None, "", None, False
        if self.region is None:
            reason = "no prediction yet"
        elif not self.region:
            reason = f"no region: heatmap peak {float(self.stable.max()):.3f} < level {self.level:g}"
        elif xy is None:
            reason = "no tip"
        else:
            back = self._pan_region - self.pan  # frame now -> frame the region was made in
            dist = self.region.distance((xy[0] + back[0], xy[1] + back[1]))
            status = "inside" if dist <= self.margin_px else "outside"
            now = (xy[0] - self.pan[0], xy[1] - self.pan[1], xy[0], xy[1])  # tip on the tissue, and in the frame
            past = self._tips[0] if len(self._tips) == self._tips.maxlen else None
            if past is not None:
                rel_moved = math.hypot(now[0] - past[0], now[1] - past[1])
                moved = min(rel_moved, math.hypot(now[2] - past[2], now[3] - past[3]))
                # the tip a window ago, where it was on the tissue, against the current region
                past_dist = self.region.distance((past[0] + self._pan_region[0], past[1] + self._pan_region[1]))
                gained = past_dist - dist
                closing = gained >= max(cfg.min_closing_px, cfg.min_closing_ratio * rel_moved)
                approach = "idle" if moved < cfg.min_motion_px else "closing" if closing else "not_closing"
                near = min(past_dist, dist) <= self.engage_px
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
