"""Event strips for the report page: frames before an event's onset, each with the predicted
heatmap, its region, the annotated region and the safety monitor's verdict.

`event_strip` streams the event's video through a `safety.SafetyMonitor`, the same code a live
user runs, from where the monitor stage's stream of that event starts
(`monitor_score.stream_start`: 8 s before the first usable frame, or the video's first frame). The monitor re-predicts every `refresh_every` frames; the strip frames are taken on
prediction frames, so the heatmap drawn on each is the prediction made at that very frame, and
the verdict is the monitor's state there (with the tip history and stop hysteresis of the
stream so far). The annotated region of a frame is the event's keypoint track at that frame
when the manifest gives one, else its keypoints (annotated at `annot_frame`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from affordtissue.data.manifest import Event, load_track
from affordtissue.evaluation.figures import caption, overlay
from affordtissue.inference.monitor_score import monitor_config, stream_start
from affordtissue.inference.predictor import iter_source
from affordtissue.inference.safety import MonitorConfig, MonitorState, SafetyMonitor
from affordtissue.io.video import FrameSource

STATUS_COLOURS = {"inside": (60, 230, 60), "outside": (255, 210, 0), "unknown": (170, 170, 170)}


@dataclass
class StripFrame:
    """One strip frame: the drawn overlay (RGB), the monitor's state and the heatmap's peak."""

    frame: int
    s_before_onset: float
    image: np.ndarray
    state: MonitorState
    peak: float


def strip_times(event: Event, n: int, refresh_every: int, first_index: int = 0) -> list[int]:
    """Up to n frames spread over [first_frame, onset_frame), each on a prediction frame of a
    stream that starts at first_index and predicts every refresh_every frames."""
    lo, hi = int(event.first_frame), int(event.onset_frame) - 1
    if hi < lo or n < 1:
        return []
    raw = np.linspace(lo, hi, n).round().astype(int)
    snapped = {first_index + ((int(t) - first_index) // refresh_every) * refresh_every for t in raw}
    return sorted(t for t in snapped if t >= max(lo - refresh_every + 1, first_index))


def annotated_polygon(event: Event, frame: int, track: np.ndarray | None) -> np.ndarray | None:
    """(4, 2) x, y px of the annotated region in `frame` (the track's, else the keypoints); None
    where the track leaves the frame unannotated."""
    if track is not None and 0 <= frame < len(track):
        poly = np.asarray(track[frame], np.float64)
        return poly if np.isfinite(poly).all() else None
    return np.asarray(event.keypoints, np.float64)


def draw_strip_frame(frame: np.ndarray, heatmap: np.ndarray | None, state: MonitorState, rule, polygon,
                     tip=None) -> np.ndarray:
    """The frame with the heatmap over its peak, the predicted region, the annotated polygon, the
    tip (coloured by the verdict) and a caption of the verdict."""
    hm = heatmap if heatmap is not None else np.zeros(frame.shape[:2], np.float32)
    img = overlay(frame, hm, rule, polygon)
    colour = STATUS_COLOURS[state.status]
    r = max(2, round(max(img.shape[:2]) / 100))
    if tip is not None:
        cv2.circle(img, tuple(int(round(v)) for v in tip), r, colour, -1, cv2.LINE_AA)
        cv2.circle(img, tuple(int(round(v)) for v in tip), r, (0, 0, 0), 1, cv2.LINE_AA)
    if state.stop:
        h, w = img.shape[:2]
        cv2.rectangle(img, (0, 0), (w - 1, h - 1), (255, 0, 0), max(2, r))
    verdict = state.status if state.distance_px is None else f"{state.status} {state.distance_px:.0f}px"
    return caption(img, verdict + (" STOP" if state.stop else ""))


def event_strip(predictor, event: Event, n_frames: int = 6, tips: np.ndarray | None = None,
                config: MonitorConfig | None = None) -> list[StripFrame]:
    """The strip of `event` (module doc): up to n_frames frames before its onset.

    tips: (n_frames_of_video, 2) x, y px of the acting tool's tip per frame, or None (the
    monitor then says `unknown`, no tip). config: the monitor's settings (default:
    MonitorConfig.for_fps of the event's rate, predicting every 0.2 s).
    """
    fps = float(event.fps)
    cfg = config or monitor_config(fps)
    track = load_track(event)
    monitor = SafetyMonitor(predictor, event.tool, event.action, cfg, fps=fps)
    out = []
    with FrameSource.open(event.video, missing_frames=predictor.missing_frames) as src:
        first = stream_start(event, src.first_index)  # where the monitor stage's stream starts
        times = strip_times(event, n_frames, cfg.refresh_every, first)
        if not times:
            return []
        wanted = set(times)
        for i, frame in iter_source(src, times[-1], first):
            tip = None if tips is None or not 0 <= i < len(tips) or not np.isfinite(tips[i]).all() \
                else tuple(float(v) for v in tips[i])
            state = monitor.update(frame, tip)
            if i in wanted:
                img = draw_strip_frame(frame, monitor.stable, state, monitor.rule,
                                       annotated_polygon(event, i, track), tip)
                out.append(StripFrame(i, (event.onset_frame - i) / fps, img, state,
                                      float(monitor.stable.max()) if monitor.stable is not None else 0.0))
    return out
