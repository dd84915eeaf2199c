"""The safety monitor's demo (`affordtissue monitor-demo`): a synthetic clip of an unseen case
where the acting tool veers off to the wrong tissue, next to the clean clip, with the monitor run
on the model's predicted region and on the true one."""

from __future__ import annotations

import copy
import csv
import json
import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from affordtissue.constants import PAIR_NAMES
from affordtissue.data.regions import RegionRule
from affordtissue.data.targets import polygon_heatmap
from affordtissue.inference.predictor import (
    AffordancePredictor,
    ClipSpec,
    PredictError,
    iter_source,
)
from affordtissue.inference.safety import (
    ENGAGE_FRAC,
    STATUSES,
    MonitorConfig,
    MonitorState,
    Region,
    SafetyMonitor,
)
from affordtissue.io.atomic import replacing
from affordtissue.io.video import FrameSource
from affordtissue.synth.anatomy import (
    draw_clips,
    make_anatomy,
    render_world,
    site_point,
)
from affordtissue.synth.dataset import case_rng, event_rng, noise_for, timing
from affordtissue.synth.render import render_event, world_rgba, world_scale
from affordtissue.synth.scene import apply, inside_view, plan_event, smoothstep

log = logging.getLogger(__name__)
# The engage zone is found on the true target region, as evaluation thresholds targets.
TARGET_RULE = RegionRule(0.5, "absolute")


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
                    sigma_min_px: float = 4.0, clean: bool = True) -> tuple[DemoClip | None, DemoClip, dict]:
    """Render two clips of one unseen synthetic case (`case` beyond the dataset's) and event.

    clean: the synthetic benchmark's own acting-tool path, reaching the target at onset.
    deviant: the same until the tip first comes within 0.8 x `engage_px` (0.15 x frame diagonal
    by default, the monitor's default) of the target region (the training target's Gaussian,
    `sigma_*` as targets, >= 0.5), then it veers to an adjacent structure of WRONG_SITES,
    reaching it `travel_s` later ("contact"). Everything else (camera, anatomy,
    other instruments, noise) is identical. Returns (clean, deviant, info); clean False renders
    the deviant clip only (clean is then None).
    """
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
        erng = event_rng(synth_cfg, c, 0)
        plan = plan_event(anat, pair, "", erng, n, first, onset, fps, W, H)
        tip = plan.acting.tip.astype(np.float64)
        centre = plan.track.mean(axis=1)
        radius = np.linalg.norm(plan.track - centre[:, None], axis=2).max(axis=1)
        k = next((t for t in range(first, onset) if Region(polygon_heatmap(
            plan.track[t], H, W, sigma_scale, sigma_min_px), TARGET_RULE).distance(tip[t]) <= 0.8 * engage), None)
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
    noise = noise_for(synth_cfg, H, W)
    render_rng = event_rng(synth_cfg, c, 1)
    clips = [None] if not clean else []
    for name, pl, tips_, contact in (("clean", plan, tip, onset), ("deviant", deviant_plan, dev_tips, k + travel)):
        if name == "clean" and not clean:
            continue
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
        self.region = TARGET_RULE  # the region evaluation scores on targets
        self.t = -1

    def resize(self, frames):
        self.t += 1
        return np.zeros((len(frames), *self.clip.size, 3), np.uint8)

    def predict_clips(self, clips, tool, action):
        poly = self.track[min(self.t, len(self.track) - 1)]
        return polygon_heatmap(poly, *self.size, self.sigma_scale, self.sigma_min_px)[None]


def draw_monitor(frame: np.ndarray, heatmap: np.ndarray | None, state: MonitorState, tip, rule: RegionRule,
                 wrong=None) -> np.ndarray:
    """The frame with the predicted heatmap and region, the tip, the wrong site and the verdict."""
    from affordtissue.evaluation.figures import overlay

    img = overlay(frame, heatmap if heatmap is not None else np.zeros(frame.shape[:2], np.float32),
                  rule, alpha=0.45)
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

    states = []
    with FrameSource.open(clip.video) as src:
        for i, frame in iter_source(src, len(clip.tips) - 1):
            s = monitor.update(frame, clip.tips[i])
            states.append(s)
            if writer is not None:
                wrong = clip.wrong[i] if (wrong_marker and clip.wrong is not None) else None
                img = draw_monitor(frame, monitor.stable, s, clip.tips[i], monitor.rule, wrong)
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
    if pair not in PAIR_NAMES:
        raise PredictError(f"unknown pair {pair!r}; valid pairs (action-tool): {', '.join(PAIR_NAMES)}")
    action, tool = pair.split("-")
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
    predictor = AffordancePredictor.from_checkpoint(checkpoint, device) if "model" in regions else None
    fps = float(synth_cfg.fps)
    cfg = config or MonitorConfig.for_fps(fps)
    with replacing(out, folder=True) as work:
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
                summary.setdefault("region_rule", {})[region] = monitor.rule.as_dict()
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
    return summary


VEER_CASE = 1000  # the veering clips' first synthetic case (beyond the dataset's: unseen)


def write_veers(synth_cfg, out, case: int = VEER_CASE) -> list[dict]:
    """Render one veering clip per tool-action pair (make_demo_clips' deviant clip) into folder
    `out` (replaced when complete): `<pair>.mp4`, `<pair>_tips.npy` (float32 (n, 2) tip per frame)
    `<pair>_track.npy` (the target polygon per frame) and `veers.json`, whose records (name, pair,
    tool, action, fps, video, tips and track relative to the folder, deviation_start, contact, wrong_site, case) `inference.monitor_score` scores."""
    records = []
    with replacing(Path(out), folder=True) as work:
        for p, pair in enumerate(PAIR_NAMES):
            _, dev, info = make_demo_clips(synth_cfg, work, p, case, clean=False)
            video = work / f"{pair}.mp4"
            Path(dev.video).rename(video)
            np.save(work / f"{pair}_tips.npy", dev.tips.astype(np.float32))
            np.save(work / f"{pair}_track.npy", dev.track.astype(np.float32))
            action, tool = pair.split("-")
            records.append({"name": pair, "pair": pair, "tool": tool, "action": action, "fps": info["fps"],
                            "video": video.name, "tips": f"{pair}_tips.npy", "track": f"{pair}_track.npy", "deviation_start": dev.deviation_start,
                            "contact": dev.contact, "wrong_site": dev.wrong_site, "case": info["case"],
                            "first_frame": info["first_frame"], "onset_frame": info["onset_frame"]})
        (work / "veers.json").write_text(json.dumps({"veers": records}, indent=1) + "\n")
    return records
