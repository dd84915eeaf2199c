"""Scoring the safety monitor on recorded events: false stops before a nominal onset, `unknown`
frames, and how soon a veering tool is stopped.

A *nominal* event is an annotated event of the test split: the tool reaches the annotated
region at onset, so any stop between the event's first usable frame and its onset is a false
stop. A *veering* clip (the monitor demo's, `synth.monitor_demo.write_veers`) follows the
same approach until `deviation_start`, then heads for other tissue, reached at `contact`: the
monitor should stop it between the two. Both stream the video through a `safety.SafetyMonitor`
with the acting tool's tip per frame (NaN or a missing tip: unknown), with `monitor_config(fps)`:
a veering clip from its first frame, a nominal event from WARMUP_S before its first usable frame
(`stream_start`; the video's first frame where that is earlier), the report's strips the same.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from affordtissue.inference.predictor import iter_source
from affordtissue.inference.safety import MonitorConfig, MonitorState, SafetyMonitor
from affordtissue.io.video import FrameSource

PREDICT_EVERY_S = 0.2  # the monitor re-predicts this often in the evaluation and the report's strips
# A nominal event's stream starts this long before its first usable frame: ten of the monitor's
# 0.8 s smoothing time constants (an older frame's weight is below e^-10), not the start of an
# hour-long video.
WARMUP_S = 8.0


def stream_start(event, first_index: int = 0) -> int:
    """The frame index a nominal event's monitor stream starts at (module doc)."""
    return max(int(first_index), int(event.first_frame) - int(round(WARMUP_S * float(event.fps))))


def monitor_config(fps: float) -> MonitorConfig:
    """The monitor settings the evaluation scores: MonitorConfig.for_fps, predicting every 0.2 s."""
    return MonitorConfig.for_fps(fps, refresh_every=max(1, round(PREDICT_EVERY_S * float(fps))))


def stream(predictor, video, tool: str, action: str, fps: float, tips, last: int,
           config: MonitorConfig | None = None, missing_frames: str = "error",
           start: int | None = None) -> dict[int, MonitorState]:
    """The monitor's state per video frame index, from `start` (default: the video's first frame)
    to `last` (tips: (n, 2) px per frame index, or None)."""
    monitor = SafetyMonitor(predictor, tool, action, config or monitor_config(fps), fps=fps)
    out = {}
    with FrameSource.open(video, missing_frames=missing_frames) as src:
        for i, frame in iter_source(src, last, start):
            tip = None if tips is None or not 0 <= i < len(tips) else tips[i]
            out[i] = monitor.update(frame, tip)
    return out


def score_nominal(predictor, event, tips, config=None, missing_frames: str = "error") -> dict:
    """One nominal event: did the monitor stop before onset (frames first_frame..onset - 1)?"""
    fps, first, onset = float(event.fps), int(event.first_frame), int(event.onset_frame)
    states = stream(predictor, event.video, event.tool, event.action, fps, tips, onset - 1, config, missing_frames,
                    start=stream_start(event))
    window = {i: s for i, s in states.items() if i >= first}
    stops = [i for i, s in window.items() if s.stop]
    return {"event_id": event.event_id, "pair": f"{event.action}-{event.tool}", "frames": len(window),
            "unknown_frames": sum(s.status == "unknown" for s in window.values()), "false_stop": bool(stops),
            "first_stop_frame": stops[0] if stops else None,
            "first_stop_s_before_onset": round((onset - stops[0]) / fps, 4) if stops else None,
            "stop_frames": len(stops)}


def score_veer(predictor, veer: dict, config=None) -> dict:
    """One veering clip (a `veers.json` record): the first stop after the deviation starts."""
    fps, k, contact = float(veer["fps"]), int(veer["deviation_start"]), int(veer["contact"])
    tips = np.load(veer["tips"])
    states = stream(predictor, veer["video"], veer["tool"], veer["action"], fps, tips, contact, config)
    fired = next((i for i, s in states.items() if s.stop and i >= k), None)
    return {"name": veer["name"], "pair": f"{veer['action']}-{veer['tool']}", "deviation_start": k,
            "contact": contact, "stopped": fired is not None,
            "frames_to_stop": None if fired is None else fired - k,
            "stopped_before_contact": fired is not None and fired <= contact,
            "stopped_before_start": any(s.stop for i, s in states.items() if i < k)}


def load_veers(path) -> list[dict]:
    """The records of a veers.json (paths made absolute against its folder)."""
    path = Path(path)
    doc = json.loads(path.read_text())
    out = []
    for r in doc.get("veers", []):
        out.append({**r, **{k: str(path.parent / r[k]) for k in ("video", "tips", "track") if r.get(k)}})
    return out


@dataclass
class MonitorScore:
    nominal: list
    veers: list

    def summary(self) -> dict:
        """The headline figures (the DVC metrics file); per-event records are in `records`."""
        n = self.nominal
        frames = sum(r["frames"] for r in n)
        out = {"nominal_events": len(n),
               "false_stop_rate": round(float(np.mean([r["false_stop"] for r in n])), 6) if n else None,
               "false_stops": int(sum(r["false_stop"] for r in n)),
               "unknown_share": round(sum(r["unknown_frames"] for r in n) / frames, 6) if frames else None,
               "veer_events": len(self.veers)}
        if self.veers:
            hit = [r["frames_to_stop"] for r in self.veers if r["stopped"]]
            out.update({"veers_stopped": len(hit), "veer_stop_rate": round(len(hit) / len(self.veers), 6),
                        "veer_frames_to_stop_mean": round(float(np.mean(hit)), 4) if hit else None,
                        "veer_frames_to_stop_max": int(max(hit)) if hit else None})
        return out

    def records(self) -> dict:
        return {"nominal": self.nominal, "veers": self.veers}
