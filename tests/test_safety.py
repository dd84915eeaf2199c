"""The safety monitor: buffer at the trained stride, refresh rate, status, stop rule, bad input.

Most tests drive the monitor with a stub predictor whose region is a fixed disc, so the stop
rule is checked on scripted tip paths; the last ones use the tiny trained run (conftest.py).
"""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from affordtissue import cli
from affordtissue.data.regions import RegionRule
from affordtissue.inference.predictor import ClipSpec, PredictError
from affordtissue.inference.safety import MonitorConfig, SafetyMonitor
from affordtissue.io.video import FrameSource, preprocess_frames

H, W = 96, 160
CENTRE, RADIUS = (110.0, 48.0), 10.0


class DiscPredictor:
    """Stub with the predictor interface the monitor uses: a disc of probability 0.9 (or `peak`)."""

    def __init__(self, peak=0.9, clip=ClipSpec(4, 2, (16, 16)), region=RegionRule(0.5, "absolute")):
        self.clip, self.peak, self.calls, self.region = clip, peak, [], region
        ys, xs = np.mgrid[0:32, 0:32] + 0.5
        scale = np.array([W / 32, H / 32])
        d = np.hypot(xs * scale[0] - CENTRE[0], ys * scale[1] - CENTRE[1])
        self.probs = np.where(d <= RADIUS, peak, 0.02).astype(np.float32)

    def resize(self, frames):
        return preprocess_frames(np.asarray(frames), self.clip.size)

    def predict_clips(self, clips, tool, action):
        self.calls.append(clips.copy())
        return self.probs[None]


def frame(value=0):
    return np.full((H, W, 3), value, np.uint8)


def run_path(monitor, path):
    return [monitor.update(frame(), tip) for tip in path]


def line(a, b, n):
    return [(a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t) for t in np.linspace(0, 1, n)]


START = (20.0, 20.0)


def test_clean_approach_never_stops():
    m = SafetyMonitor(DiscPredictor(), "hook", "dissect")
    states = run_path(m, line(START, CENTRE, 30) + [CENTRE] * 10)
    assert not any(s.stop for s in states)
    assert states[0].status == "outside" and states[-1].status == "inside"
    assert states[-1].distance_px == 0.0
    d = [s.distance_px for s in states[:25]]
    assert all(b < a for a, b in zip(d, d[1:]))  # the distance shrinks along the approach


def veer_path(turn_gap=18.0, veer_px=45.0, speed=3.0):
    """Approach the disc, then at `turn_gap` px from its edge veer off at right angles to
    tissue `veer_px` away (the wrong site); returns (path, turn frame)."""
    c, start = np.array(CENTRE), np.array(START)
    u = (c - start) / np.linalg.norm(c - start)
    turn = c - u * (RADIUS + turn_gap)
    n_in = int(np.linalg.norm(turn - start) / speed)
    wrong = turn + np.array([-u[1], u[0]]) * veer_px
    return line(start, turn, n_in + 1) + line(turn, wrong, int(veer_px / speed) + 1)[1:], n_in


def test_deviation_flagged_within_detection_delay():
    cfg = MonitorConfig()
    path, turn = veer_path()
    m = SafetyMonitor(DiscPredictor(), "hook", "dissect", cfg)
    states = run_path(m, path)
    assert m.engage_px == pytest.approx(0.15 * math.hypot(H, W))
    assert not any(s.stop for s in states[:turn + 1])
    fired = next(i for i, s in enumerate(states) if s.stop)
    assert turn < fired <= turn + cfg.detection_delay
    assert "not closing" in states[fired].reason
    assert fired < len(states) - 1  # before the tip reaches the wrong tissue (the path's end)


def test_far_from_the_region_only_a_stop_already_raised_counts():
    # a tool moving about far from the target (beyond engage_px) is not flagged ...
    far = line((15.0, 80.0), (60.0, 85.0), 10) + line((60.0, 85.0), (20.0, 90.0), 10)
    assert not any(s.stop for s in run_path(SafetyMonitor(DiscPredictor(), "hook", "dissect"), far))
    # ... nor with a smaller engage zone is the veer above (it starts 18 px from the region)
    path, _ = veer_path()
    assert not any(s.stop for s in run_path(SafetyMonitor(DiscPredictor(), "hook", "dissect", engage_px=10), path))


def test_leaving_the_region_stops_after_trigger_frames():
    cfg = MonitorConfig(trigger_frames=3, margin_px=2.0)
    m = SafetyMonitor(DiscPredictor(), "hook", "dissect", cfg)
    out = line(CENTRE, (CENTRE[0] + 40, CENTRE[1]), 21)  # 2 px per frame to the right
    states = run_path(m, [CENTRE] * 8 + out)
    first_out = next(i for i, s in enumerate(states) if s.status == "outside")
    fired = next(i for i, s in enumerate(states) if s.stop)
    assert fired == first_out + cfg.trigger_frames - 1


def test_one_noisy_tip_does_not_stop_and_stop_clears_with_hysteresis():
    cfg = MonitorConfig(trigger_frames=3, clear_frames=4)
    m = SafetyMonitor(DiscPredictor(), "hook", "dissect", cfg)
    path = [CENTRE] * 10
    path[6] = (CENTRE[0], CENTRE[1] + 40)  # one wild tip detection
    assert not any(s.stop for s in run_path(m, path))

    m = SafetyMonitor(DiscPredictor(), "hook", "dissect", cfg)
    away = line(CENTRE, (CENTRE[0] - 60, CENTRE[1]), 16)
    back = line(away[-1], CENTRE, 16)
    states = run_path(m, [CENTRE] * 6 + away + back + [CENTRE] * 6)
    stops = [s.stop for s in states]
    assert any(stops) and not stops[-1]
    raised = stops.index(True)
    cleared = next(i for i in range(raised, len(stops)) if not stops[i])
    safe_before = [s.status == "inside" or s.approach == "closing" for s in states[cleared - cfg.clear_frames + 1:cleared + 1]]
    assert all(safe_before)


def test_idle_tool_outside_is_not_a_violation():
    m = SafetyMonitor(DiscPredictor(), "hook", "dissect")
    states = run_path(m, [START] * 20)
    assert all(s.status == "outside" and not s.stop for s in states)
    assert states[-1].approach == "idle"


def test_unknown_without_tip_or_region():
    m = SafetyMonitor(DiscPredictor(), "hook", "dissect")
    s = m.update(frame(), None)
    assert s.status == "unknown" and s.distance_px is None and s.reason == "no tip"
    m = SafetyMonitor(DiscPredictor(peak=0.3), "hook", "dissect")
    s = m.update(frame(), CENTRE)
    assert s.status == "unknown" and "no region" in s.reason and not s.stop
    m = SafetyMonitor(DiscPredictor(peak=0.3), "hook", "dissect", threshold=0.2)
    assert m.update(frame(), CENTRE).status == "inside"


def test_buffer_at_trained_stride_and_refresh_rate():
    pred = DiscPredictor(clip=ClipSpec(4, 3, (16, 16)))
    m = SafetyMonitor(pred, "hook", "dissect", refresh_every=4)
    states = [m.update(frame(10 * i), None) for i in range(14)]
    assert [s.refreshed for s in states] == [i % 4 == 0 for i in range(14)]
    assert [s.prediction_age for s in states] == [i % 4 for i in range(14)]
    assert len(pred.calls) == 4
    for call, t in zip(pred.calls, (0, 4, 8, 12)):
        # frames t-9, t-6, t-3, t; before the stream's start the first frame repeats
        want = [10 * max(t - k * 3, 0) for k in (3, 2, 1, 0)]
        assert call.shape == (1, 4, 16, 16, 3)
        assert [int(c[0, 0, 0]) for c in call[0]] == want


def test_bad_input():
    with pytest.raises(PredictError, match="valid tools: hook, grasper, scissors, clipper"):
        SafetyMonitor(DiscPredictor(), "scalpel", "dissect")
    with pytest.raises(PredictError, match="valid actions"):
        SafetyMonitor(DiscPredictor(), "hook", "burn")
    with pytest.raises(PredictError, match="valid tool/action pairs"):
        SafetyMonitor(DiscPredictor(), "hook", "clip")
    m = SafetyMonitor(DiscPredictor(), "hook", "dissect")
    m.update(frame(), None)
    with pytest.raises(PredictError, match=r"size 80x96 \(WxH\) differs from the stream's first frame 160x96"):
        m.update(np.zeros((96, 80, 3), np.uint8), None)
    with pytest.raises(PredictError, match="uint8 RGB"):
        m.update(np.zeros((96, 160), np.uint8), None)
    with pytest.raises(ValueError, match="trigger_frames must be >= 1"):
        MonitorConfig(trigger_frames=0)
    with pytest.raises(ValueError, match="no region rule"):
        SafetyMonitor(DiscPredictor(region=None), "hook", "dissect")


def test_the_monitor_acts_on_the_predictors_region_rule():
    # peak 0.3: no region under the absolute rule at 0.5, the disc under the relative rule
    assert SafetyMonitor(DiscPredictor(peak=0.3), "hook", "dissect").update(frame(), CENTRE).status == "unknown"
    rel = SafetyMonitor(DiscPredictor(peak=0.3, region=RegionRule(0.5, "relative")), "hook", "dissect")
    assert rel.rule == RegionRule(0.5, "relative") and rel.update(frame(), CENTRE).status == "inside"
    over = SafetyMonitor(DiscPredictor(region=RegionRule(0.5, "relative")), "hook", "dissect",
                         threshold=0.95, threshold_mode="absolute")
    assert over.rule == RegionRule(0.95, "absolute") and over.update(frame(), CENTRE).status == "unknown"


# ---- with the tiny trained run (conftest.py) ----


def test_monitor_predicts_what_the_predictor_does(tiny_run):
    from affordtissue.inference.predictor import AffordancePredictor

    predictor = AffordancePredictor.from_checkpoint(tiny_run.checkpoint)
    ev = tiny_run.events[0]
    with FrameSource.open(ev.video) as src:
        frames = [src.read([i])[i] for i in range(12)]
    m = SafetyMonitor(predictor, ev.tool, ev.action, refresh_every=5)
    for i, f in enumerate(frames):
        s = m.update(f, (80.0, 48.0))
        if s.refreshed:  # the buffer at the trained stride is the decode stage's context
            np.testing.assert_allclose(m.heatmap, predictor.predict(frames[:i + 1], ev.tool, ev.action), atol=1e-4)
    assert [i for i in range(12) if i % 5 == 0] == [0, 5, 10]
    assert s.timings["total"] > 0 and s.prediction_age == 1
    assert m.rule == predictor.region == RegionRule(0.5, "relative")  # the rule evaluate scored


def test_monitor_demo_stops_before_contact_on_the_veer_and_not_on_the_clean_approach(tiny_run, tmp_path):
    params = yaml.safe_load((Path(__file__).resolve().parents[1] / "params.yaml").read_text())
    params["synth"].update(dataclasses.asdict(tiny_run.configs["synth"]))
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    out = tmp_path / "demo"
    argv = ["monitor-demo", "--checkpoint", str(tiny_run.checkpoint), "--params", str(tmp_path / "params.yaml"),
            "--out", str(out), "--device", "cpu"]
    assert cli.main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    truth = summary["results"]["truth"]
    dev, clean = truth["deviant"], truth["clean"]
    assert clean["first_stop_frame"] is None  # quiet on the clean approach
    assert dev["deviation_start"] < dev["first_stop_frame"] < dev["contact_frame"]  # fires before contact
    # the model's region: the tiny model is undertrained, so only the plumbing is checked here
    assert set(summary["results"]["model"]) == {"clean", "deviant"}
    assert sorted(p.name for p in out.iterdir()) == ["model_clean.mp4", "model_deviant.mp4", "summary.json",
                                                     "timeline.csv", "truth_clean.mp4", "truth_deviant.mp4"]
    assert cli.main(argv) == 2  # the output exists: refused without --overwrite


# ---- a jittering region, a still tip; the monitor scored on events (inference.monitor_score) ----


class JitterPredictor(DiscPredictor):
    """The disc, its centre moved by up to `jitter` px (uniform, seeded) at every prediction: a
    model whose region jumps from frame to frame while the scene stands still."""

    def __init__(self, jitter=8.0, seed=0, **kw):
        super().__init__(**kw)
        self.rng, self.jitter = np.random.default_rng(seed), jitter

    def predict_clips(self, clips, tool, action):
        dx, dy = self.rng.uniform(-self.jitter, self.jitter, 2)
        ys, xs = np.mgrid[0:32, 0:32] + 0.5
        d = np.hypot(xs * W / 32 - CENTRE[0] - dx, ys * H / 32 - CENTRE[1] - dy)
        return np.where(d <= RADIUS, self.peak, 0.02).astype(np.float32)[None]


@pytest.mark.parametrize("offset", [0.0, 6.0, 14.0])  # at the centre, just inside, 4 px outside the disc
@pytest.mark.parametrize("config", [MonitorConfig(), MonitorConfig.for_fps(25, refresh_every=5)])
def test_a_still_tip_inside_or_near_a_jittering_region_is_never_stopped(offset, config):
    for seed in range(3):
        m = SafetyMonitor(JitterPredictor(seed=seed), "hook", "dissect", config)
        states = run_path(m, [(CENTRE[0] - offset, CENTRE[1])] * 80)
        assert not any(s.stop or s.violation for s in states), (offset, seed)
        assert all(s.approach in ("idle", None) for s in states)


def test_the_stable_region_is_the_predictions_moving_average():
    pred = JitterPredictor(jitter=10.0)
    m = SafetyMonitor(pred, "hook", "dissect", MonitorConfig(smooth_frames=4))
    maps = []
    for _ in range(6):
        m.update(frame(), CENTRE)
        maps.append(m.heatmap.copy())
    want = maps[0]
    for h in maps[1:]:
        want = want + (1 - math.exp(-1 / 4)) * (h - want)
    np.testing.assert_allclose(m.stable, want, atol=1e-5)
    assert not np.allclose(m.stable, m.heatmap)  # the region is not the latest prediction's


def test_monitor_score_on_the_tiny_runs_events_and_veers_with_the_true_region(tiny_run, tmp_path):
    from affordtissue.data.manifest import labelled_frames, load_tips, load_track
    from affordtissue.inference.monitor_score import (
        MonitorScore,
        load_veers,
        score_nominal,
        score_veer,
    )
    from affordtissue.synth.monitor_demo import TruthRegion, write_veers

    H_, W_ = tiny_run.configs["synth"].height, tiny_run.configs["synth"].width
    nominal = []
    events = [e for e in tiny_run.events if e.kind == "onset"]  # nominal approaches (no concurrent events)
    for ev in events:
        track = load_track(ev)  # annotated on [first_frame, onset]: other frames hold the nearest annotation
        annotated = np.flatnonzero(labelled_frames(track))
        nearest = annotated[np.abs(np.arange(len(track))[:, None] - annotated[None]).argmin(axis=1)]
        truth = TruthRegion(track[nearest], (H_, W_), ClipSpec(4, 2, (8, 8)))
        nominal.append(score_nominal(truth, ev, load_tips(ev)))
    write_veers(tiny_run.configs["synth"], tmp_path / "veers")
    veers = []
    for v in load_veers(tmp_path / "veers" / "veers.json"):
        veers.append(score_veer(TruthRegion(np.load(v["track"]), (H_, W_), ClipSpec(4, 2, (8, 8))), v))
    s = MonitorScore(nominal, veers).summary()
    # unknown: the frames where the acting tool's tip is out of view (the contract records no tip there)
    hidden = [~np.isfinite(load_tips(e)[e.first_frame:e.onset_frame]).all(axis=1) for e in events]
    assert s["nominal_events"] == len(events) and s["false_stops"] == 0
    assert s["unknown_share"] == pytest.approx(np.concatenate(hidden).mean(), abs=1e-3)
    assert s["veer_events"] == 6 and s["veers_stopped"] == 6  # every veer of every pair is stopped ...
    assert all(not r["stopped_before_start"] and r["frames_to_stop"] > 0 for r in veers)  # ... after it starts
    ev = events[0]
    assert nominal[0]["frames"] == ev.onset_frame - ev.first_frame


def test_the_monitor_stage_writes_the_monitors_figures(tiny_run, tmp_path):
    from affordtissue.synth.monitor_demo import write_veers

    params = tmp_path / "params.yaml"
    p = dict(tiny_run.params)
    p["data"] = {**p["data"], "root": str(tiny_run.synth_dir), "input": str(tiny_run.synth_dir / "index.csv")}
    params.write_text(yaml.safe_dump(p))
    write_veers(tiny_run.configs["synth"], tmp_path / "veers")
    d = tmp_path / "m"
    argv = ["evaluate", "--params", str(params), "--samples", str(tiny_run.samples), "--stores", str(tiny_run.root),
            "--manifest", str(tiny_run.manifest), "--checkpoint", str(tiny_run.checkpoint),
            "--out", str(d / "full.json"), "--frames-out", str(d / "frames.csv"), "--curve-out", str(d / "curve.csv"),
            "--predictions", str(d / "pred.npz"), "--figure", str(d / "fig.png")]
    assert cli.main(argv) == 0
    argv = ["monitor", "--params", str(params), "--manifest", str(tiny_run.manifest), "--checkpoint",
            str(tiny_run.checkpoint), "--frames", str(d / "frames.csv"), "--veers", str(tmp_path / "veers" / "veers.json"),
            "--out", str(d / "monitor.json"), "--events-out", str(d / "monitor_events.json")]
    assert cli.main(argv) == 0
    summary = json.loads((d / "monitor.json").read_text())
    records = json.loads((d / "monitor_events.json").read_text())
    test_events = {e.event_id for e in tiny_run.events if e.split == "test"}
    assert {r["event_id"] for r in records["nominal"]} == test_events
    assert summary["nominal_events"] == len(test_events)
    assert summary["false_stops"] == sum(r["false_stop"] for r in records["nominal"])
    assert 0 <= summary["unknown_share"] <= 1 and summary["veer_events"] == 6
    assert summary["veers_stopped"] == sum(r["stopped"] for r in records["veers"])


def test_a_nominal_events_stream_starts_a_warm_up_before_its_first_usable_frame():
    """An event late in a long video is streamed from WARMUP_S before its first usable frame, not
    from the video's first frame; an early one from the video's first frame."""
    from types import SimpleNamespace

    from affordtissue.inference.monitor_score import WARMUP_S, stream_start

    late = SimpleNamespace(first_frame=9000, fps=25.0)
    assert stream_start(late) == 9000 - round(WARMUP_S * 25) == 8800
    assert stream_start(late, first_index=8900) == 8900
    assert stream_start(SimpleNamespace(first_frame=30, fps=10.0), first_index=0) == 0
