"""A streaming safety monitor on the predicted affordance region (DESIGN.md 7, the paper's
"early safe stop").

`SafetyMonitor.update(frame, tip)` takes one RGB frame at a time and, when known, the acting
tool's tip (x, y) in that frame's pixels. It keeps the past frames the model needs (clip.frames
at clip.stride, resized once on arrival with the decode stage's resize), re-predicts the region
every `refresh_every` frames (the encoder is the expensive part), and reports per frame:

- `status`: `inside` (the tip is within `margin_px` of the predicted region), `outside`, or
  `unknown` (no tip, no prediction yet, or no pixel of the heatmap reaches `threshold`);
- `distance_px`: from the tip to the region (0 inside it), in the frame's pixels;
- `stop`: the debounced stop signal.

The stop rule. An approaching tool is outside the region until it arrives, so "outside" alone
cannot be the alarm. A frame *violates* when the tip is outside the region and not closing in
on it: over the last `closing_window` frames it moved (at least `min_motion_px`) but its
distance to the current region fell by less than `min_closing_px` or by less than
`min_closing_ratio` of the distance it moved (0.5: it heads more than about 60 degrees off the
region). That covers a tip leaving the region and a tool heading for other tissue, including
one that passes the region by; a tool at rest outside the region is idle, not a violation. Hysteresis: `stop` rises after `trigger_frames` consecutive violating frames and
falls after `clear_frames` consecutive safe frames (inside, or closing in); unknown and idle
frames neither count nor reset. A deviation that starts at frame k (from then on the tip, outside
the region, heads off it as above) is flagged by frame k + closing_window + trigger_frames - 1
at the latest (`MonitorConfig.detection_delay`), as long as the prediction keeps a region.

Assumptions: the stream runs at the training videos' frame rate (the stride is in frames);
the tip is the tool's working point (what `synth` and the manifest keypoints call tip); depth
is unknown, so "contact" cannot be seen and the monitor judges the 2D path only.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from collections import deque
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from .predict import DEFAULT_THRESHOLD, PredictError, check_pair, region_contours
from .targets import resize_heatmap

log = logging.getLogger(__name__)

STATUSES = ("inside", "outside", "unknown")


@dataclass(frozen=True)
class MonitorConfig:
    """Monitor settings (module doc); frames are stream frames."""

    refresh_every: int = 1          # frames between predictions (1: every frame)
    threshold: float = DEFAULT_THRESHOLD  # region = heatmap >= threshold (absolute probability)
    margin_px: float = 0.0          # tolerance band around the region that still counts as inside
    trigger_frames: int = 3         # consecutive violating frames that raise stop
    clear_frames: int = 5           # consecutive safe frames that clear it
    closing_window: int = 5         # frames over which closing in is judged
    min_closing_px: float = 1.0     # distance the tip must gain on the region over the window
    min_closing_ratio: float = 0.5  # ... and that share of the distance it moved (heading cone)
    min_motion_px: float = 1.0      # a tip that moved less over the window is idle

    def __post_init__(self):
        for name in ("refresh_every", "trigger_frames", "clear_frames", "closing_window"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"MonitorConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("margin_px", "min_closing_px", "min_closing_ratio", "min_motion_px"):
            if float(getattr(self, name)) < 0:
                raise ValueError(f"MonitorConfig.{name} must be >= 0, got {getattr(self, name)}")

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
    """The thresholded heatmap's outer contours, with signed point distances."""

    def __init__(self, heatmap: np.ndarray, threshold: float):
        self.heatmap = heatmap
        self.contours = region_contours(heatmap, threshold)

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
        self.region = Region(self.heatmap, self.config.threshold)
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
        self._tips.append(xy)

        status, dist, approach, reason = "unknown", None, None, ""
        if self.region is None:
            reason = "no prediction yet"
        elif not self.region:
            reason = f"no region: heatmap peak {float(self.heatmap.max()):.3f} < threshold {cfg.threshold:g}"
        elif xy is None:
            reason = "no tip"
        else:
            dist = self.region.distance(xy)
            status = "inside" if dist <= cfg.margin_px else "outside"
            past = self._tips[0] if len(self._tips) == self._tips.maxlen else None
            if past is not None:
                moved = math.hypot(xy[0] - past[0], xy[1] - past[1])
                gained = self.region.distance(past) - dist  # same region: camera-stale but fair
                closing = gained >= max(cfg.min_closing_px, cfg.min_closing_ratio * moved)
                approach = "idle" if moved < cfg.min_motion_px else "closing" if closing else "not_closing"
        violation = status == "outside" and approach == "not_closing"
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
