"""Live prediction: parity with the evaluate stage, the CLI's outputs, and every bad input."""

import copy
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from affordtissue import cli
from affordtissue.data.regions import RegionRule, region_polygon
from affordtissue.data.samples import read_clips
from affordtissue.data.targets import resize_heatmap
from affordtissue.evaluation.scoring import evaluate_model
from affordtissue.inference.predictor import (
    AffordancePredictor,
    FramePrediction,
    PredictError,
)
from affordtissue.inference.writers import read_heatmaps, write_prediction
from affordtissue.io.video import FrameSource, VideoReadError
from affordtissue.model.checkpoint import (
    CheckpointMismatch,
    save_checkpoint,
    trained_settings,
)

# float16 feature cache vs live float32 features rounded the same way: equal up to float noise.
ATOL = 1e-4


@pytest.fixture(scope="module")
def predictor(tiny_run):
    return AffordancePredictor.from_checkpoint(tiny_run.checkpoint)


def read_all(video, stop):
    with FrameSource.open(video) as src:
        got = src.read(range(stop + 1))
    return np.stack([got[i] for i in range(stop + 1)])


def test_predict_equals_evaluate_stage(tiny_run, predictor):
    summary, records, probs, rows = evaluate_model(tiny_run.model, tiny_run.data, "cpu", predictor.region)
    idx = tiny_run.data.index
    events = {e.event_id: e for e in tiny_run.events}
    assert len(rows) >= 2
    for k, r in enumerate(rows):
        ev, t0 = events[idx.columns["event_id"][r]], int(idx.columns["t0"][r])
        frames = read_all(ev.video, t0)
        # the same pixels the decode stage cached, from the shared resize and context indices
        np.testing.assert_array_equal(predictor.resize(frames[predictor.context(len(frames))]),
                                      read_clips(tiny_run.samples, int(r), int(r) + 1)[0])
        low = predictor.predict(frames, ev.tool, ev.action, full_size=False)
        np.testing.assert_allclose(low, probs[k], atol=ATOL, rtol=0)
        full = predictor.predict(frames, ev.tool, ev.action)
        assert full.shape == (ev.height, ev.width)
        np.testing.assert_allclose(full, resize_heatmap(probs[k], ev.height, ev.width), atol=ATOL, rtol=0)
    # The streaming path (one decoding pass, batched) gives the same as one clip at a time.
    r = rows[0]
    ev = events[idx.columns["event_id"][r]]
    t0s = [int(idx.columns["t0"][q]) for q in rows if idx.columns["event_id"][q] == ev.event_id]
    out = list(predictor.predict_source(ev.video, ev.tool, ev.action, times=t0s, batch_size=2))
    assert [p.t0 for p in out] == sorted(t0s)
    for p in out:
        k = next(k for k, q in enumerate(rows) if idx.columns["event_id"][q] == ev.event_id and int(idx.columns["t0"][q]) == p.t0)
        np.testing.assert_allclose(p.probs, probs[k], atol=ATOL, rtol=0)


def test_prompt_and_settings_come_from_the_checkpoint(tiny_run, predictor):
    ts = tiny_run.meta["text_store"]
    assert predictor.prompt("hook", "dissect") in ts["prompts"]
    assert predictor.clip.frames == 4 and predictor.clip.stride == 2 and predictor.clip.size == (32, 32)
    assert predictor.target_size == (16, 16)
    assert trained_settings(tiny_run.meta)["vision_encoder.name"] == "swin3d_t"
    # the live text embedding is the stored row
    from affordtissue.constants import PAIRS
    from affordtissue.data.prompts import prompt_row

    row = prompt_row(PAIRS.index(("dissect", "hook")))
    np.testing.assert_allclose(predictor.text_embedding("hook", "dissect")[0].numpy(),
                               tiny_run.data.text_table[row].numpy(), atol=1e-5)


def test_region_polygon():
    yy, xx = np.mgrid[0:96, 0:160] + 0.5
    heat = np.exp(-((xx - 100) ** 2 + (yy - 40) ** 2) / (2 * 12.0**2)).astype(np.float32)
    heat += 0.8 * np.exp(-((xx - 30) ** 2 + (yy - 70) ** 2) / (2 * 4.0**2))
    poly = region_polygon(heat, RegionRule(0.5, "absolute"))
    area = cv2.contourArea(poly.astype(np.float32))
    want = np.pi * (12.0 * np.sqrt(2 * np.log(2))) ** 2  # the Gaussian's half-maximum disc
    assert abs(area - want) / want < 0.1
    assert np.allclose(poly.mean(axis=0), (100, 40), atol=1.5)  # the larger blob, not the small one
    assert region_polygon(heat * 0.4, RegionRule(0.5, "absolute")) is None
    # relative: the region of a low but well-placed heatmap is where it is highest
    low = region_polygon(heat * 0.4, RegionRule(0.5, "relative"))
    assert np.allclose(low, poly)


def predict_cli(tiny_run, tmp_path, *extra, video=None, out="out", event=None):
    ev = event or tiny_run.events[0]
    argv = ["predict", "--checkpoint", str(tiny_run.checkpoint), "--video", str(video or ev.video),
            "--tool", ev.tool, "--action", ev.action, "--out", str(tmp_path / out), *extra]
    return cli.main(argv)


def test_cli_writes_heatmaps_regions_and_overlay(tiny_run, predictor, tmp_path):
    ev = tiny_run.events[0]
    frames = [3, 10, 17]
    assert predict_cli(tiny_run, tmp_path, "--frames", *map(str, frames)) == 0
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == ["heatmaps.npy", "overlay.mp4", "regions.json"]
    low = np.load(out / "heatmaps.npy")  # at the decoder's resolution; read_heatmaps resizes
    assert low.shape == (3, *tiny_run.configs["targets"].px) and low.dtype == np.float16
    heat = read_heatmaps(out)
    assert heat.shape == (3, ev.height, ev.width)
    doc = json.loads((out / "regions.json").read_text())
    assert [r["frame"] for r in doc["frames"]] == frames and doc["tool"] == ev.tool
    assert {"polygon", "area_px", "peak", "peak_prob", "time_s"} <= set(doc["frames"][0])
    all_frames = read_all(ev.video, 17)
    for k, t in enumerate(frames):
        want = predictor.predict(all_frames[:t + 1], ev.tool, ev.action)
        np.testing.assert_allclose(heat[k].astype(np.float32), want, atol=2e-3)
    cap = cv2.VideoCapture(str(out / "overlay.mp4"))
    n = 0
    while cap.grab():
        n += 1
    assert n == 3
    # HDF5 heatmaps and PNG overlays; every frame by default, here every 8th
    assert predict_cli(tiny_run, tmp_path, "--every", "8", "--heatmap-format", "h5", "--overlay", "png", out="h5") == 0
    import h5py

    with h5py.File(tmp_path / "h5" / "heatmaps.h5") as f:
        assert list(f["frames"][:]) == [0, 8, 16, 24]
        assert f["heatmaps"].shape == (4, *low.shape[1:]) and list(f.attrs["frame_size"]) == [ev.height, ev.width]
    assert read_heatmaps(tmp_path / "h5").shape == (4, ev.height, ev.width)
    assert sorted(p.name for p in (tmp_path / "h5" / "overlay").iterdir())[0] == "000000.png"


def write_frame_folder(folder, frames, leave_out=()) -> Path:
    """RGB frames as a numbered PNG folder (frame i is 00000i.png), without `leave_out`."""
    folder.mkdir()
    for i, f in enumerate(frames):
        if i not in leave_out:
            cv2.imwrite(str(folder / f"{i:06d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    return folder


def test_frame_folder_gives_the_same_heatmaps(tiny_run, predictor, tmp_path):
    ev = tiny_run.events[0]
    frames = read_all(ev.video, 12)
    folder = write_frame_folder(tmp_path / "frames", frames)
    got = list(predictor.predict_source(folder, ev.tool, ev.action))
    assert [p.t0 for p in got] == list(range(13))
    np.testing.assert_allclose(got[-1].heatmap, predictor.predict(frames, ev.tool, ev.action), atol=ATOL)


# ---- bad input: clear errors, no partial outputs ----


def assert_nothing_written(tmp_path, out="out"):
    assert not (tmp_path / out).exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(f".{out}.")]  # no temp folder left


@pytest.mark.parametrize("tool,action,message", [
    ("scalpel", "dissect", "unknown tool 'scalpel'; valid tools: hook, grasper, scissors, clipper"),
    ("hook", "burn", "unknown action 'burn'; valid actions: dissect, grasp, clip, cut"),
    ("hook", "cut", "valid tool/action pairs: hook/dissect, grasper/dissect, scissors/dissect, "
                    "grasper/grasp, clipper/clip, scissors/cut"),
])
def test_unknown_tool_or_action(tiny_run, predictor, tmp_path, capsys, tool, action, message):
    with pytest.raises(PredictError, match=message):
        predictor.predict(np.zeros((3, 96, 160, 3), np.uint8), tool, action)
    ev = tiny_run.events[0]
    argv = ["predict", "--checkpoint", str(tiny_run.checkpoint), "--video", ev.video, "--tool", tool,
            "--action", action, "--out", str(tmp_path / "out")]
    assert cli.main(argv) == 2
    assert message in capsys.readouterr().err
    assert_nothing_written(tmp_path)


def test_frames_of_another_size(tiny_run, predictor, tmp_path):
    frames = [np.zeros((96, 160, 3), np.uint8)] * 3 + [np.zeros((90, 160, 3), np.uint8)]
    with pytest.raises(PredictError, match=r"frame 3 has shape \(90, 160, 3\), frame 0 had \(96, 160, 3\)"):
        predictor.predict(frames, "hook", "dissect")
    with pytest.raises(PredictError, match="uint8 RGB"):
        predictor.predict(np.zeros((3, 96, 160), np.uint8), "hook", "dissect")
    # a frame folder whose 6th frame has another size fails mid-stream and leaves nothing
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(8):
        cv2.imwrite(str(folder / f"{i:03d}.png"), np.zeros((96 if i != 5 else 80, 160, 3), np.uint8))
    assert predict_cli(tiny_run, tmp_path, video=folder) == 2
    assert_nothing_written(tmp_path)
    with pytest.raises(VideoReadError, match="005.png: frame size 160x80 differs from the folder's first frame 160x96"):
        list(predictor.predict_source(folder, "hook", "dissect"))


def test_empty_unreadable_or_missing_video(tiny_run, predictor, tmp_path, capsys):
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(os.urandom(4096))
    no_images = tmp_path / "no_images"
    no_images.mkdir()
    for video, message in [(empty, "cannot open video"), (junk, "cannot open video"),
                           (no_images, "frame folder holds no images"),
                           (tmp_path / "missing.mp4", "video file or frame folder not found")]:
        assert predict_cli(tiny_run, tmp_path, video=video) == 2
        err = capsys.readouterr().err
        assert message in err or "no decodable frames" in err, err
        assert_nothing_written(tmp_path)
    # asking for frames past the end: an error naming the frame, and still nothing written
    assert predict_cli(tiny_run, tmp_path, "--frames", "5", "500") == 2
    assert "frame 500 requested" in capsys.readouterr().err
    assert_nothing_written(tmp_path)


def test_missing_checkpoint(tiny_run, tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        AffordancePredictor.from_checkpoint(tmp_path / "nope.safetensors")
    ev = tiny_run.events[0]
    argv = ["predict", "--checkpoint", str(tmp_path / "nope.safetensors"), "--video", ev.video, "--tool", ev.tool,
            "--action", ev.action, "--out", str(tmp_path / "out")]
    assert cli.main(argv) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    assert_nothing_written(tmp_path)


def test_existing_output_needs_overwrite(tiny_run, tmp_path, capsys):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("x")
    assert predict_cli(tiny_run, tmp_path, "--frames", "3") == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert (tmp_path / "out" / "keep.txt").exists()
    assert predict_cli(tiny_run, tmp_path, "--frames", "3", "--overwrite", "--overlay", "none") == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["heatmaps.npy", "regions.json"]


def tampered(tiny_run, tmp_path, edit) -> Path:
    meta = copy.deepcopy(tiny_run.meta)
    edit(meta)
    path = tmp_path / "tampered.safetensors"
    save_checkpoint(path, tiny_run.model, tiny_run.model_args, meta)
    return path


@pytest.mark.parametrize("edit,message", [
    (lambda m: m["video_store"].update(seed=1), "vision state_sha256: live '.*', checkpoint"),
    (lambda m: m["video_store"].update(mean=[0.5, 0.5, 0.5]), r"vision mean: live \[0.43216.*checkpoint \[0.5, 0.5, 0.5\]"),
    (lambda m: m["text_store"].update(weights_sha256="0" * 64), "text weights_sha256: live .*, checkpoint '0000"),
    (lambda m: m["video_store"].update(clip_stride=3), "clip stride: video store 3, decoded samples 2"),
    (lambda m: m["video_store"].update(stages=[3]), "feature channels|vision stages"),
    (lambda m: m.pop("video_store"), "no 'video_store'"),
])
def test_checkpoint_trained_on_other_encoders_or_clips_is_refused(tiny_run, tmp_path, edit, message):
    with pytest.raises(CheckpointMismatch, match=message):
        AffordancePredictor.from_checkpoint(tampered(tiny_run, tmp_path, edit))


def test_checkpoint_not_matching_params_is_refused(tiny_run, tmp_path, capsys):
    with pytest.raises(CheckpointMismatch, match=r"clip.frames: checkpoint 4, expected 8"):
        AffordancePredictor.from_checkpoint(tiny_run.checkpoint, expect={"clip.frames": 8})
    params = yaml.safe_load((Path(__file__).resolve().parents[1] / "params.yaml").read_text())
    params["clip"] = {"frames": 4, "stride": 2, "px": [32, 32]}
    params["vision_encoder"]["name"] = "r3d_18"
    params["stores"]["video"]["r3d_18_clip"] = {"encoder": "r3d_18", "context": "clip"}
    params["targets"]["px"] = [16, 16]  # the decoder's output at 32 px (load_params checks the whole file)
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    assert predict_cli(tiny_run, tmp_path, "--params", str(tmp_path / "params.yaml")) == 2
    err = capsys.readouterr().err
    assert "vision_encoder.name: checkpoint 'swin3d_t', expected 'r3d_18'" in err and "clip.frames" not in err
    assert_nothing_written(tmp_path)


def test_a_1_fps_checkpoint_on_a_25_fps_video_takes_frames_1_s_apart(tiny_run, tmp_path, capsys):
    """Trained on 1 fps frames at stride 1 (CholecT50's labelled frames), run on a 25 fps
    laparoscope: the context frames are 25 source frames apart, covering the trained 3 s."""
    path = tampered(tiny_run, tmp_path, lambda m: (m.update(fps=1.0), m["samples"]["clip"].update(stride=1),
                                                   m["video_store"].update(clip_stride=1)))
    predictor = AffordancePredictor.from_checkpoint(path)
    assert predictor.clip.fps == 1.0 and predictor.clip.span_s == 3.0
    video = tmp_path / "laparoscope.mp4"
    rng = np.random.default_rng(0)
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (64, 48))
    for i in range(120):
        f = np.full((48, 64, 3), (2 * i) % 256, np.uint8)
        f[:, :, 1] = rng.integers(0, 255, (48, 64))
        w.write(f)
    w.release()
    seen = []
    real = predictor.predict_clips
    predictor.predict_clips = lambda clips, tool, action: (seen.append(clips.copy()), real(clips, tool, action))[1]
    (p,) = list(predictor.predict_source(video, "hook", "dissect", times=[110]))
    frames = read_all(video, 110)
    want = predictor.resize(frames[[35, 60, 85, 110]])  # 1 s apart at 25 fps
    np.testing.assert_array_equal(seen[0][0], want)
    assert predictor.context(111, fps=25.0) == [35, 60, 85, 110]
    np.testing.assert_allclose(predictor.predict(frames, "hook", "dissect", fps=25.0), p.heatmap, atol=ATOL)
    assert "25 source frames (1 s) apart" in predictor.describe_context(25.0)
    # at the trained rate nothing changes; the CLI says what it took
    assert predictor.context(111, fps=1.0) == predictor.context(111) == [107, 108, 109, 110]
    argv = ["predict", "--checkpoint", str(path), "--video", str(video), "--tool", "hook", "--action", "dissect",
            "--frames", "110", "--overlay", "none", "--out", str(tmp_path / "out")]
    assert cli.main(argv) == 0
    assert "the checkpoint was trained at 1 fps" in capsys.readouterr().err
    doc = json.loads((tmp_path / "out" / "regions.json").read_text())
    assert doc["clip"]["trained_fps"] == 1.0 and "covering the trained 3 s" in doc["context_frames"]


def test_the_monitor_takes_the_trained_time_span_too(tiny_run, tmp_path):
    from affordtissue.inference.safety import SafetyMonitor

    path = tampered(tiny_run, tmp_path, lambda m: (m.update(fps=5.0), m["samples"]["clip"].update(stride=1),
                                                   m["video_store"].update(clip_stride=1)))
    predictor = AffordancePredictor.from_checkpoint(path)
    seen = []
    real = predictor.predict_clips
    predictor.predict_clips = lambda clips, tool, action: (seen.append(clips.copy()), real(clips, tool, action))[1]
    m = SafetyMonitor(predictor, "hook", "dissect", fps=10.0, refresh_every=1)
    frames = [np.full((96, 160, 3), 10 * i, np.uint8) for i in range(8)]
    for f in frames:
        m.update(f, None)
    # at 10 fps a 5 fps stride of 1 is 2 stream frames: frames 1, 3, 5, 7 for the 8th update
    want = predictor.resize(np.stack([frames[i] for i in (1, 3, 5, 7)]))
    np.testing.assert_array_equal(seen[-1][0], want)


def test_predict_holds_gaps_of_a_sparse_frame_folder_as_the_checkpoint_was_decoded(tiny_run, tmp_path, capsys):
    ev = tiny_run.events[0]
    frames = read_all(ev.video, 12)
    # the public CholecT50 snapshot keeps only labelled frames
    folder = write_frame_folder(tmp_path / "sparse", frames, leave_out=(4, 5, 9))
    base = ["predict", "--video", str(folder), "--tool", ev.tool, "--action", ev.action, "--frames", "12",
            "--overlay", "none"]
    assert cli.main([*base, "--checkpoint", str(tiny_run.checkpoint), "--out", str(tmp_path / "a")]) == 2
    assert "frame 4 is missing" in capsys.readouterr().err  # decoded with missing_frames: error
    held = tampered(tiny_run, tmp_path, lambda m: m["samples"]["decode"].update(missing_frames="hold"))
    assert cli.main([*base, "--checkpoint", str(held), "--out", str(tmp_path / "b")]) == 0
    assert cli.main([*base, "--checkpoint", str(tiny_run.checkpoint), "--missing-frames", "hold",
                     "--out", str(tmp_path / "c")]) == 0
    np.testing.assert_array_equal(np.load(tmp_path / "b" / "heatmaps.npy"), np.load(tmp_path / "c" / "heatmaps.npy"))


def test_predicts_region_is_the_region_evaluate_scored(tiny_run, tmp_path):
    """One region rule: the checkpoint records eval's, and predict's regions.json draws it."""
    from affordtissue.config import section
    from affordtissue.data.targets import gaussian_heatmap
    from affordtissue.evaluation.metrics import score_frame

    e = section(tiny_run.params, "eval")
    scored = RegionRule(e.threshold, e.threshold_mode)
    predictor = AffordancePredictor.from_checkpoint(tiny_run.checkpoint)
    assert predictor.region == scored
    _, records, probs, rows = evaluate_model(tiny_run.model, tiny_run.data, "cpu", scored)
    idx, r = tiny_run.data.index, rows[0]
    ev = next(x for x in tiny_run.events if x.event_id == idx.columns["event_id"][r])
    t0 = int(idx.columns["t0"][r])
    pred = resize_heatmap(probs[0], ev.height, ev.width)
    assert predict_cli(tiny_run, tmp_path, "--frames", str(t0), "--overlay", "none", event=ev) == 0
    doc = json.loads((tmp_path / "out" / "regions.json").read_text())
    (rec,) = doc["frames"]
    assert doc["threshold_mode"] == scored.mode and doc["threshold"] == scored.threshold
    live = read_heatmaps(tmp_path / "out")[0]
    want = resize_heatmap(probs[0].astype(np.float16).astype(np.float32), ev.height, ev.width)
    assert np.array_equal(scored.mask(live), scored.mask(want))
    assert rec["region_area_px"] == int(scored.mask(live).sum()) > 0
    # and it is the region HD/ASSD were computed on
    target = gaussian_heatmap(idx.centroids[r], float(idx.sigmas[r]), ev.height, ev.width)
    again = score_frame(pred, target, idx.centroids[r], e.threshold, relative=scored.relative)
    assert again["hd"] == pytest.approx(records[0]["hd"]) and again["empty"] == 0.0


def _fragmented(rng, n_blobs, h=56, w=56):
    """A decoder-size map of n_blobs Gaussian blobs of random heights: a fragmented region."""
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    m = np.zeros((h, w), np.float32)
    for _ in range(n_blobs):
        cx, cy, s, a = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(1.5, 6), rng.uniform(0.3, 1)
        m = np.maximum(m, a * np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * s * s)))
    return m


def test_regions_json_is_one_record_and_its_peak_lies_in_its_polygon(tmp_path):
    """Fragmented maps (2-6 blobs): the polygon is the component that holds the peak, its area
    that component's, and the peak lies inside the polygon on every frame."""
    rng = np.random.default_rng(0)
    H, W = 944, 1536
    frame = np.zeros((H, W, 3), np.uint8)
    preds = []
    for t in range(40):
        low = _fragmented(rng, int(rng.integers(2, 7)))
        preds.append(FramePrediction(t, frame, low))
    for rule in (RegionRule(0.5, "relative"), RegionRule(0.2, "relative"), RegionRule(0.3, "absolute")):
        doc = write_prediction(iter(preds), tmp_path / rule.mode / str(rule.threshold), rule, overlay="none", fps=15)
        assert sum(r["components"] > 1 for r in doc["frames"]) >= 10  # the maps are fragmented
        full = read_heatmaps(tmp_path / rule.mode / str(rule.threshold))
        for rec, hm in zip(doc["frames"], full):
            if rec["polygon"] is None:
                assert rec["area_px"] == 0 and not rule.mask(hm).any()
                continue
            poly = np.array(rec["polygon"], np.float32).reshape(-1, 1, 2)
            assert cv2.pointPolygonTest(poly, tuple(rec["peak"]), False) >= 0, rec
            assert rec["area_px"] <= rec["region_area_px"] == int(rule.mask(hm).sum())
            assert (rec["area_px"] == rec["region_area_px"]) == (rec["components"] == 1)


def test_heatmaps_are_stored_at_the_decoders_resolution(tmp_path):
    """A 10 s 1536x944 clip at 15 fps: under 20 MB of heatmaps (150 frames of 56x56 float16)."""
    H, W = 944, 1536
    frame = np.zeros((H, W, 3), np.uint8)
    rng = np.random.default_rng(1)
    lows = [_fragmented(rng, 3) for _ in range(10)]
    preds = (FramePrediction(t, frame, lows[t % 10]) for t in range(150))
    doc = write_prediction(preds, tmp_path / "out", RegionRule(0.5, "relative"), overlay="none", fps=15)
    size = (tmp_path / "out" / "heatmaps.npy").stat().st_size
    assert size < 20e6 and size / 150 < 56 * 56 * 2 + 200
    assert doc["frame_size"] == [H, W] and doc["heatmap_size"] == [56, 56]
    back = read_heatmaps(tmp_path / "out")
    assert back.shape == (150, H, W)
    np.testing.assert_allclose(back[3], resize_heatmap(lows[3], H, W), atol=2e-3)


def test_predict_warns_in_one_line_on_a_video_unlike_the_training_data(tiny_run, tmp_path, capsys):
    td = tiny_run.meta["training_data"]
    assert td["sources"] == ["synthetic"] and td["fps"] == [10.0] and td["frame_sizes"] == [[96, 160]]
    assert td["cases"] == len({e.case_id for e in tiny_run.events if e.split == "train"})
    ev = tiny_run.events[0]
    assert predict_cli(tiny_run, tmp_path, "--frames", "5", "--overlay", "none") == 0
    assert "warning" not in capsys.readouterr().err  # a video like the training data
    # the same clip at another size and rate
    frames = read_all(ev.video, 12)
    video = tmp_path / "other.mp4"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 15.0, (200, 120))
    for i in range(13):
        w.write(cv2.cvtColor(cv2.resize(frames[i], (200, 120)), cv2.COLOR_RGB2BGR))
    w.release()
    assert predict_cli(tiny_run, tmp_path, "--frames", "5", "--overlay", "none", out="b", video=video) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "warning" in ln]
    assert len(lines) == 1, lines
    assert "200x120 (WxH) vs trained 160x96" in lines[0] and "15 fps vs trained 10" in lines[0]
    assert "synthetic benchmark only" in lines[0]
    doc = json.loads((tmp_path / "b" / "regions.json").read_text())
    assert doc["data_warning"] == lines[0] and doc["training_data"] == td


def test_predict_help_is_fast_it_imports_no_torch():
    import subprocess
    import sys

    from affordtissue.data.regions import MODES
    from affordtissue.pipeline import predict

    assert predict.MODES == MODES
    code = ("import sys; from affordtissue.cli import main\n"
            "try:\n    main(['predict', '--help'])\nexcept SystemExit:\n    pass\n"
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**os.environ}).stdout
    assert "--overlay" in out and out.strip().endswith("False"), out[-300:]


def test_overlay_plays_at_the_rate_of_the_predicted_frames(tiny_run, tmp_path):
    assert predict_cli(tiny_run, tmp_path, "--every", "4") == 0
    cap = cv2.VideoCapture(str(tmp_path / "out" / "overlay.mp4"))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(tiny_run.events[0].fps / 4, rel=1e-3)
    cap.release()
