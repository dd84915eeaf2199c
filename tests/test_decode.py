"""The decode stage on tiny generated videos and frame folders: sampling, pixels, targets,
augmented views, bad inputs (error and skip), atomic writes and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import yaml
from conftest import repo_params

from affordtissue.cli import main as cli_main
from affordtissue.config import TargetConfig
from affordtissue.data import augment as aug
from affordtissue.data.manifest import Event, load_manifest, write_manifest
from affordtissue.data.samples import (
    LAYOUT,
    clip_shape,
    fingerprint,
    load_index,
    read_clips,
)
from affordtissue.data.targets import polygon_centroid, polygon_mask
from affordtissue.io.video import FrameSource, VideoReadError, preprocess_frames
from affordtissue.pipeline.decode import (
    DecodeError,
    context_indices,
    decode_manifest,
    eval_target_frames,
    train_target_frames,
)

W, H, FPS = 160, 120, 25.0
KP = ((50.0, 30.0), (100.0, 40.0), (95.0, 85.0), (45.0, 75.0))
TARGETS = TargetConfig(sigma_scale=0.5, sigma_min_px=2.0, px=(30, 40))


def tiny_params(**overrides) -> dict:
    """The repository's params (the only defaults) with the tiny decode settings below."""
    p = repo_params()
    for sec, vals in {
        "clip": {"frames": 4, "stride": 2, "px": [60, 80]},
        # decode reads no targets; 32x40 is the decoder's output at 60x80, so the file loads whole
        # (load_params checks the token grid; the pixels control's grid, rounded down, is 3x5: left out)
        "targets": {"sigma_scale": 0.5, "sigma_min_px": 2.0, "px": [32, 40]},
        "ablations": {"variants": {"full": {}}},
        "sampling": {"train_frames": 3, "val_frames": 2, "eval_frames": 4, "eval_bias": 2.0,
                     "min_pre_action": 6, "on_short": "error"},
        "augment": {"enabled": True, "views": 1, "seed": 0, "hflip": 0.5, "scale": [0.9, 1.15],
                    "rotate_deg": 10.0, "translate": 0.06, "brightness": 0.15, "contrast": 0.15},
        "decode": {"on_bad_video": "error"},
        "split": {"seed": 0, "fractions": {"train": 0.6, "val": 0.2, "test": 0.2}},
    }.items():
        p[sec].update(vals)
    for dotted, v in overrides.items():
        sec, key = dotted.split(".")
        p[sec][key] = v
    return p


def textured(i: int, seed: int = 0) -> np.ndarray:
    """A BGR frame with smooth texture and a moving bar: distinct, decodable content per frame."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 255, (H // 8, W // 8, 3), dtype=np.uint8)
    f = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_LINEAR)
    f = np.roll(f, 2 * i, axis=1)
    cv2.rectangle(f, ((3 * i) % W, 10), ((3 * i) % W + 6, 50), (255, 255, 255), -1)
    return f


def quad_frame(i: int, poly=KP) -> np.ndarray:
    """Dark noisy background with a bright filled quadrilateral at `poly` (continuous pixels)."""
    rng = np.random.default_rng(i)
    f = rng.integers(0, 40, (H, W, 3), dtype=np.uint8)
    pts = np.round((np.asarray(poly) - 0.5) * 16).astype(np.int32)
    cv2.fillPoly(f, [pts], (255, 255, 255), lineType=cv2.LINE_8, shift=4)
    return f


def write_mp4(path: Path, n: int, draw=textured, fps: float = FPS, size=(W, H)) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    for i in range(n):
        w.write(draw(i))
    w.release()
    return path


def write_folder(path: Path, indices, draw=textured, digits: int = 6) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    for i in indices:
        cv2.imwrite(str(path / f"{i:0{digits}d}.png"), draw(i))
    return path


def event(video, eid, onset, first, split, case=None, kp=KP, track="", fps=FPS, w=W, h=H) -> Event:
    return Event(event_id=eid, case_id=case or f"case-{eid}", source="test", video=str(video), fps=fps,
                 width=w, height=h, tool="hook", action="dissect", onset_frame=onset, first_frame=first,
                 annot_frame=onset, keypoints=kp, track=str(track), split=split)


def plain_read(video: Path) -> list[np.ndarray]:
    """Every frame of a video or folder as RGB, by a plain cv2 loop (the reference)."""
    if video.is_dir():
        return [cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB) for f in sorted(video.glob("*.png"))]
    cap, out = cv2.VideoCapture(str(video)), []
    while True:
        ok, f = cap.read()
        if not ok:
            return out
        out.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


# ---------------------------------------------------------------------------------------------
# Sampling


def test_context_indices_hand_computed():
    assert context_indices(5, 4, 2) == [0, 1, 3, 5]          # 5-6 = -1 padded to 0
    assert context_indices(2, 4, 2) == [0, 0, 0, 2]          # -4, -2, 0, 2
    assert context_indices(30, 3, 8) == [14, 22, 30]
    assert context_indices(12, 4, 2, 10) == [10, 10, 10, 12]  # folder starting at frame 10


def test_eval_target_frames_hand_computed_stable_and_early():
    # range [10, 30): L = 20; q = ((i + .5) / 4) ** 2 = .015625, .140625, .390625, .765625
    assert eval_target_frames(range(10, 30), 4, 2.0) == [10, 12, 17, 25]
    assert eval_target_frames(range(0, 10), 5, 1.0) == [1, 3, 5, 7, 9]      # unbiased: mid-quantiles
    assert eval_target_frames(range(0, 8), 8, 2.0) == list(range(8))        # collisions -> next free
    assert eval_target_frames(range(0, 5), 8, 2.0) == list(range(5))        # fewer frames than asked
    runs = [eval_target_frames(range(100, 175), 8, 2.0) for _ in range(3)]
    assert runs[0] == runs[1] == runs[2] and len(set(runs[0])) == 8
    assert np.mean(runs[0]) < 100 + 75 / 2 - 10                       # biased towards early frames
    assert all(100 <= t < 175 for t in runs[0])


def test_train_target_frames_distinct_in_range_seeded():
    a = train_target_frames(range(20, 40), 5, np.random.default_rng(3))
    assert a == sorted(set(a)) and len(a) == 5 and all(20 <= t < 40 for t in a)
    assert a == train_target_frames(range(20, 40), 5, np.random.default_rng(3))
    assert train_target_frames(range(0, 3), 5, np.random.default_rng(0)) == [0, 1, 2]


# ---------------------------------------------------------------------------------------------
# Frame sources


def test_frame_source_video_and_folder(tmp_path):
    video = write_mp4(tmp_path / "v.mp4", 20)
    ref = plain_read(video)
    with FrameSource.open(video, expected_fps=FPS, expected_size=(H, W)) as src:
        got = src.read([3, 0, 7, 7, 19])
        assert sorted(got) == [0, 3, 7, 19]
        for i, f in got.items():
            np.testing.assert_array_equal(f, ref[i])
        np.testing.assert_array_equal(src.read([2])[2], ref[2])   # backwards: decoded again
        with pytest.raises(VideoReadError, match=r"v\.mp4: frame 25 requested but decoding ended after frame 19"):
            src.read([25])
    folder = write_folder(tmp_path / "frames", range(612, 620))
    with FrameSource.open(folder) as src:
        assert (src.first_index, src.last_index, src.size) == (612, 619, (H, W))
        got = src.read([600, 612, 615])                            # before the start: first frame
        np.testing.assert_array_equal(got[600], got[612])
        np.testing.assert_array_equal(got[615], cv2.cvtColor(textured(615), cv2.COLOR_BGR2RGB))
    named = tmp_path / "named"
    named.mkdir()
    for i, name in enumerate(["b.png", "a.png", "c.png"]):
        cv2.imwrite(str(named / name), textured(i))
    with FrameSource.open(named) as src:                            # non-integer stems: position
        assert src.first_index == 0
        np.testing.assert_array_equal(src.read([0])[0], cv2.cvtColor(textured(1), cv2.COLOR_BGR2RGB))


def test_preprocess_frames_is_inter_area():
    frames = np.stack([cv2.cvtColor(textured(i), cv2.COLOR_BGR2RGB) for i in range(3)])
    out = preprocess_frames(frames, (60, 80))
    assert out.shape == (3, 60, 80, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out[1], cv2.resize(frames[1], (80, 60), interpolation=cv2.INTER_AREA))


# ---------------------------------------------------------------------------------------------
# The store


@pytest.fixture
def four_sources(tmp_path):
    """A train video with two events, a val video, a test folder from 0, a test folder from 100."""
    va = write_mp4(tmp_path / "a.mp4", 60, lambda i: textured(i, 1))
    vb = write_mp4(tmp_path / "b.mp4", 40, lambda i: textured(i, 2))
    fc = write_folder(tmp_path / "c" / "frames", range(0, 30), lambda i: textured(i, 3))
    fd = write_folder(tmp_path / "d", range(100, 135), lambda i: textured(i, 4))
    events = [
        event(va, "a1", 40, 20, "train", case="A"), event(va, "a2", 55, 45, "train", case="A"),
        event(vb, "b1", 30, 5, "val", case="B"),
        event(fc, "c1", 25, 3, "test", case="C"), event(fd, "d1", 130, 104, "test", case="D"),
    ]
    write_manifest(events, tmp_path / "manifest.csv")
    return tmp_path / "manifest.csv", {"A": va, "B": vb, "C": fc, "D": fd}


def test_store_frames_and_indices(four_sources, tmp_path):
    manifest, videos = four_sources
    params = tiny_params()
    counts = decode_manifest(manifest, tmp_path / "out" / "samples.h5", params)
    ix = load_index(tmp_path / "out" / "samples.h5", TARGETS)
    cols = ix.columns
    # Hand-computed eval frames (bias 2): b1 [5, 30) n=2 -> 5 + floor(25 * [.0625, .5625]);
    # c1 [3, 25) n=4 -> 3 + floor(22 * [.0156, .1406, .3906, .7656]); d1 [104, 130) likewise.
    t0 = {e: sorted({int(t) for t, ee in zip(cols["t0"], cols["event_id"]) if ee == e}) for e in set(cols["event_id"])}
    assert t0["b1"] == [6, 19]
    assert t0["c1"] == [3, 6, 11, 19]
    assert t0["d1"] == [104, 107, 114, 123]
    assert len(t0["a1"]) == 3 and all(20 <= t < 40 for t in t0["a1"])
    assert len(t0["a2"]) == 3 and all(45 <= t < 55 for t in t0["a2"])
    # Order: split, manifest order, t0, view; train samples have an augmented view each.
    assert list(cols["sample_id"][:2]) == [f"a1@{t0['a1'][0]}v0", f"a1@{t0['a1'][0]}v1"]
    assert list(cols["split"]) == ["train"] * 12 + ["val"] * 2 + ["test"] * 8
    assert list(cols["view"][:12]) == [0, 1] * 6 and (cols["view"][12:] == 0).all()
    assert counts["events"] == {"train": 2, "val": 1, "test": 2} and counts["views"] == 6
    # Frame indices, start padding included (d1@104: [98, 100, 102, 104] -> folder starts at 100).
    d104 = list(cols["sample_id"]).index("d1@104v0")
    assert ix.frame_indices[d104].tolist() == [100, 100, 102, 104]
    c3 = list(cols["sample_id"]).index("c1@3v0")
    assert ix.frame_indices[c3].tolist() == [0, 0, 1, 3]
    # Pixels: view-0 clips equal a plain cv2 read at those indices, resized by preprocess_frames.
    clips = read_clips(ix.path, 0, len(ix))
    refs = {k: plain_read(v) for k, v in videos.items()}
    first = {"A": 0, "B": 0, "C": 0, "D": 100}
    for r in np.flatnonzero(cols["view"] == 0):
        case = cols["case_id"][r]
        frames = np.stack([refs[case][i - first[case]] for i in ix.frame_indices[r]])
        np.testing.assert_array_equal(clips[r], preprocess_frames(frames, (60, 80)))
        assert ix.frame_indices[r].tolist() == context_indices(cols["t0"][r], 4, 2, first[case])
    assert clips.shape == (22, 4, 60, 80, 3)
    with h5py.File(ix.path) as f:
        assert f.attrs["layout"] == LAYOUT and clip_shape(f) == (22, 4, 60, 80, 3)
        assert f["frames"].chunks == (1, 60, 80, 3) and f["clip_frames"].shape == (22, 4)
        # Each needed source frame once: no two stored frames of a video are the same index.
        assert len(f["frames"]) == len({(c, int(i)) for c, row in zip(cols["case_id"], ix.frame_indices)
                                        for i in row})
    assert ix.attrs["fingerprint"] == fingerprint(cols["sample_id"], ix.attrs["params"], ix.attrs["frames_sha256"])
    assert ix.attrs["params"]["clip"] == {"frames": 4, "stride": 2, "px": [60, 80]}
    assert set(ix.attrs["params"]) == {"clip", "sampling", "augment", "decode", "split"}
    assert ix.attrs["code_version"]
    assert ix.heatmaps.shape == (22, 30, 40) and (ix.frame_size == [H, W]).all()


def test_store_is_deterministic_and_order_independent(four_sources, tmp_path):
    manifest, _ = four_sources
    params = tiny_params()
    decode_manifest(manifest, tmp_path / "s1.h5", params)
    events = load_manifest(manifest)
    write_manifest(events[::-1], tmp_path / "reversed.csv")
    decode_manifest(tmp_path / "reversed.csv", tmp_path / "s2.h5", params)
    a, b = load_index(tmp_path / "s1.h5", TARGETS), load_index(tmp_path / "s2.h5", TARGETS)
    assert sorted(a.columns["sample_id"]) == sorted(b.columns["sample_id"])
    ca, cb = read_clips(a.path, 0, len(a)), read_clips(b.path, 0, len(b))
    pos_b = {s: i for i, s in enumerate(b.columns["sample_id"])}
    for i, s in enumerate(a.columns["sample_id"]):
        j = pos_b[s]
        assert a.columns["aug"][i] == b.columns["aug"][j]
        np.testing.assert_array_equal(ca[i], cb[j])
        np.testing.assert_array_equal(a.polygons[i], b.polygons[j])
    decode_manifest(manifest, tmp_path / "s3.h5", params)
    assert (tmp_path / "s3.h5").read_bytes() == (tmp_path / "s1.h5").read_bytes()  # DVC sees no change
    c = load_index(tmp_path / "s3.h5", TARGETS)
    assert (c.columns["sample_id"] == a.columns["sample_id"]).all() and (c.columns["aug"] == a.columns["aug"]).all()
    np.testing.assert_array_equal(read_clips(c.path, 0, len(c)), ca)


GEOMETRIC = {
    "none": {"augment.views": 0},
    "hflip": {"augment.hflip": 1.0, "augment.scale": [1.0, 1.0], "augment.rotate_deg": 0.0,
              "augment.translate": 0.0},
    "rotate": {"augment.hflip": 0.0, "augment.scale": [1.0, 1.0], "augment.rotate_deg": 25.0,
               "augment.translate": 0.0},
    "scale": {"augment.hflip": 0.0, "augment.scale": [0.7, 0.8], "augment.rotate_deg": 0.0,
              "augment.translate": 0.0},
    "translate": {"augment.hflip": 0.0, "augment.scale": [1.0, 1.0], "augment.rotate_deg": 0.0,
                  "augment.translate": 0.12},
    "all": {"augment.views": 3, "augment.rotate_deg": 20.0, "augment.translate": 0.1},
}


@pytest.mark.parametrize("variant", list(GEOMETRIC))
def test_targets_land_on_the_bright_quad(tmp_path, variant):
    folder = write_folder(tmp_path / "quad", range(40), quad_frame)
    write_manifest([event(folder, "q", 35, 10, "train")], tmp_path / "m.csv")
    decode_manifest(tmp_path / "m.csv", tmp_path / "s.h5", tiny_params(**GEOMETRIC[variant]))
    ix = load_index(tmp_path / "s.h5", TARGETS)
    # The aug records stay Python strings: a numpy str array would pad every row to the longest.
    assert ix.columns["aug"].dtype == object and ix.columns["aug"].nbytes == 8 * len(ix)
    clips = read_clips(ix.path, 0, len(ix))
    sx, sy = 80 / W, 60 / H
    for r in range(len(ix)):
        poly = ix.polygons[r].astype(np.float64)
        if ix.columns["view"][r] == 0:
            np.testing.assert_allclose(poly, KP)
            assert ix.columns["aug"][r] == ""
        else:
            rec = json.loads(ix.columns["aug"][r])
            np.testing.assert_allclose(poly, aug.transform_points(np.array(rec["matrix"]), KP), atol=1e-4)
            if variant == "hflip":
                assert rec["hflip"] and np.allclose(poly[:, 0], W - np.array(KP)[:, 0], atol=1e-4)
        expected = polygon_mask(poly * [sx, sy], 60, 80)
        for t in range(clips.shape[1]):  # the quad is drawn in every frame, so every frame agrees
            bright = clips[r, t].min(axis=-1) > 128
            assert iou(bright, expected) > 0.75, (variant, r, t, iou(bright, expected))
        # The heatmap peaks at the polygon centroid (in heatmap pixels).
        cy, cx = np.unravel_index(np.argmax(ix.heatmaps[r]), ix.heatmaps[r].shape)
        c = polygon_centroid(poly) * [40 / W, 30 / H]
        assert abs(cx + 0.5 - c[0]) <= 1.0 and abs(cy + 0.5 - c[1]) <= 1.0
        np.testing.assert_allclose(ix.centroids[r], polygon_centroid(poly), atol=1e-3)
    n_views = 0 if variant == "none" else GEOMETRIC[variant].get("augment.views", 1)
    assert len(ix) == 3 * (1 + n_views) and (ix.columns["view"] <= n_views).all()


def test_track_gives_the_polygon_at_t0(tmp_path):
    shift = lambda i: tuple((x + i, y) for x, y in KP)  # noqa: E731 - the quad drifts right
    video = write_mp4(tmp_path / "drift.mp4", 40, lambda i: quad_frame(i, shift(i)))
    track = np.array([shift(i) for i in range(40)], np.float32)
    np.save(tmp_path / "drift.npy", track)
    ev = event(video, "d", 35, 10, "test", kp=shift(35), track=tmp_path / "drift.npy")
    write_manifest([ev], tmp_path / "m.csv")
    decode_manifest(tmp_path / "m.csv", tmp_path / "s.h5", tiny_params())
    ix = load_index(tmp_path / "s.h5", TARGETS)
    clips = read_clips(ix.path, 0, len(ix))
    for r in range(len(ix)):
        t0 = int(ix.columns["t0"][r])
        np.testing.assert_allclose(ix.polygons[r], track[t0])
        expected = polygon_mask(track[t0] * [80 / W, 60 / H], 60, 80)
        assert iou(clips[r, -1].min(axis=-1) > 128, expected) > 0.75


# ---------------------------------------------------------------------------------------------
# Bad inputs: a clear error naming the file and the manifest row, and the old store untouched


def _truncated(tmp):
    return [event(write_mp4(tmp / "short.mp4", 30), "e", 50, 20, "test")], r"short\.mp4: frame \d+ requested but decoding ended after frame 29"


def _unreadable(tmp):
    (tmp / "junk.mp4").write_bytes(b"this is not a video" * 50)
    return [event(tmp / "junk.mp4", "e", 50, 20, "test")], r"junk\.mp4: cannot open video"


def _gap(tmp):
    folder = write_folder(tmp / "gappy", [i for i in range(40) if i != 12])
    return [event(folder, "e", 35, 20, "test")], r"gappy: frame 12 is missing"


def _fps(tmp):
    return [event(write_mp4(tmp / "fps.mp4", 40), "e", 35, 20, "test", fps=30.0)], r"fps\.mp4: video runs at 25 fps but the manifest says 30"


def _size(tmp):
    return [event(write_mp4(tmp / "size.mp4", 40), "e", 35, 20, "test", w=200, h=100, kp=((1, 1), (5, 1), (5, 5), (1, 5)))], r"size\.mp4: frame size 160x120 .* disagrees with the manifest's 200x100"


def _short(tmp):
    return [event(write_mp4(tmp / "ok.mp4", 40), "e", 35, 31, "test")], r"row 3 \(event 'e'\): pre-action range \[31, 35\) has 4 frames"


BAD = {"truncated": _truncated, "unreadable": _unreadable, "gap": _gap, "fps": _fps, "size": _size, "short": _short}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_errors_and_keeps_previous_store(tmp_path, case):
    good = event(write_mp4(tmp_path / "good.mp4", 40), "g", 35, 20, "test", case="G")
    write_manifest([good], tmp_path / "good.csv")
    out = tmp_path / "out" / "samples.h5"
    decode_manifest(tmp_path / "good.csv", out, tiny_params())
    before = out.read_bytes()
    bad, pattern = BAD[case](tmp_path)
    write_manifest([good] + bad, tmp_path / "bad.csv")
    err = DecodeError if case == "short" else VideoReadError
    with pytest.raises(err, match=pattern) as info:
        decode_manifest(tmp_path / "bad.csv", out, tiny_params())
    assert "bad.csv: row 3 (event 'e')" in str(info.value)  # the manifest row (header is row 1)
    assert out.read_bytes() == before
    assert sorted(p.name for p in out.parent.iterdir()) == ["samples.h5"]  # no temp files left


def test_skip_mode_counts_and_records_skips(tmp_path):
    good = event(write_mp4(tmp_path / "good.mp4", 40), "g", 35, 20, "train", case="G")
    bad = [
        event(write_mp4(tmp_path / "short.mp4", 30), "trunc", 50, 20, "train", case="T"),  # found mid-pass
        event(tmp_path / "good.mp4", "tiny", 35, 32, "train", case="G"),                     # 3 < 6 frames
    ]
    (tmp_path / "junk.mp4").write_bytes(b"junk" * 100)
    bad.append(event(tmp_path / "junk.mp4", "junk", 35, 20, "test", case="J"))
    write_manifest(bad[:1] + [good] + bad[1:], tmp_path / "m.csv")
    params = tiny_params(**{"sampling.on_short": "skip", "decode.on_bad_video": "skip"})
    counts = decode_manifest(tmp_path / "m.csv", tmp_path / "s.h5", params)
    assert counts["skipped_short_events"] == 1
    assert counts["skipped_bad_videos"] == 2 and counts["skipped_bad_video_events"] == 2
    ix = load_index(tmp_path / "s.h5", TARGETS)
    assert set(ix.columns["event_id"]) == {"g"}
    skipped = json.loads(ix.attrs["skipped"])
    assert {s.get("event_id") or tuple(s["events"]) for s in skipped} == {"tiny", ("trunc",), ("junk",)}
    assert json.loads(ix.attrs["counts"])["skipped_bad_videos"] == 2
    # The compacted store holds exactly what a manifest of the good event alone gives.
    write_manifest([good], tmp_path / "g.csv")
    decode_manifest(tmp_path / "g.csv", tmp_path / "g.h5", params)
    ref = load_index(tmp_path / "g.h5", TARGETS)
    assert (ref.columns["sample_id"] == ix.columns["sample_id"]).all()
    np.testing.assert_array_equal(read_clips(ix.path, 0, len(ix)), read_clips(ref.path, 0, len(ref)))
    np.testing.assert_array_equal(ix.heatmaps, ref.heatmaps)
    # The truncated video's frames, written before it failed, were dropped and their space left behind.
    with h5py.File(ix.path) as a, h5py.File(ref.path) as b:
        np.testing.assert_array_equal(a["frames"][:], b["frames"][:])
        np.testing.assert_array_equal(a["clip_frames"][:], b["clip_frames"][:])
    assert (tmp_path / "s.h5").stat().st_size < (tmp_path / "g.h5").stat().st_size + 64 * 1024


def test_cli_decode(four_sources, tmp_path):
    manifest, _ = four_sources
    params = tiny_params()
    params["data"]["root"] = str(tmp_path)  # the folder holding the manifest's videos
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    out = tmp_path / "data" / "decoded" / "samples.h5"
    rc = cli_main(["decode", "--params", str(tmp_path / "params.yaml"), "--manifest", str(manifest), "--out", str(out)])
    assert rc == 0
    ix = load_index(out, TARGETS)
    assert len(ix) == 22 and ix.attrs["params"]["sampling"]["eval_frames"] == 4
    assert ix.attrs["manifest"] == str(manifest)


def test_views_disabled_and_val_test_never_augmented(four_sources, tmp_path):
    manifest, _ = four_sources
    decode_manifest(manifest, tmp_path / "s.h5", tiny_params(**{"augment.enabled": False, "augment.views": 2}))
    ix = load_index(tmp_path / "s.h5", TARGETS)
    assert (ix.columns["view"] == 0).all() and (ix.columns["aug"] == "").all()
    decode_manifest(manifest, tmp_path / "s2.h5", tiny_params(**{"augment.views": 2}))
    ix = load_index(tmp_path / "s2.h5", TARGETS)
    assert set(ix.columns["view"][ix.columns["split"] != "train"]) == {0}
    assert (np.bincount(ix.columns["view"][ix.columns["split"] == "train"]) == 6).all()


def test_warp_conventions_exact():
    """A flip about the centre is an exact mirror, at the original grid and at a resized one."""
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (2, H, W, 3), dtype=np.uint8)
    m = aug.affine_matrix(H, W, True, 1.0, 0.0, 0.0, 0.0)
    np.testing.assert_array_equal(aug.warp_frames(frames, m), frames[:, :, ::-1])
    small = preprocess_frames(frames, (60, 80))
    np.testing.assert_array_equal(aug.warp_frames(small, m, frame_size=(H, W)), small[:, :, ::-1])
    shift = aug.affine_matrix(H, W, False, 1.0, 0.0, 4.0, -2.0)  # 4 px right, 2 up = 2, -1 at half size
    out = aug.warp_frames(small, shift, frame_size=(H, W))
    np.testing.assert_array_equal(out[:, 1:-1, 2:], small[:, 2:, :-2])
    np.testing.assert_allclose(aug.transform_points(shift, [[10, 10]]), [[14, 8]])


def test_read_clips_equals_independent_reconstruction(tmp_path):
    """The frame store is lossless: every row's clip, rebuilt on its own (FrameSource ->
    preprocess_frames -> stack -> augment.apply_view for views), is what read_clips returns;
    with overlapping contexts, start padding, held-over frames (a folder with a gap) and views."""
    va = write_mp4(tmp_path / "a.mp4", 60, lambda i: textured(i, 1))
    gappy = [i for i in range(0, 40) if i not in (9, 10, 11, 17)]  # held runs inside contexts
    fg = write_folder(tmp_path / "g", gappy, lambda i: textured(i, 5))
    events = [event(va, "a1", 40, 2, "train", case="A"), event(va, "a2", 55, 30, "train", case="A"),
              event(fg, "g1", 35, 3, "test", case="G"), event(fg, "g2", 39, 30, "test", case="G")]
    write_manifest(events, tmp_path / "m.csv")
    params = tiny_params(**{"decode.missing_frames": "hold", "augment.views": 2})
    decode_manifest(tmp_path / "m.csv", tmp_path / "s.h5", params)
    ix = load_index(tmp_path / "s.h5", TARGETS)
    cols = ix.columns
    with h5py.File(tmp_path / "s.h5") as f:
        held = f["index/held"][:]
        n_frames = len(f["frames"])
    assert held.sum() > 0 and (cols["view"] == 2).any()
    assert (ix.frame_indices[:, 0] == ix.frame_indices[:, 1]).any()        # start padding
    assert n_frames < ix.frame_indices.size // 2                           # shared frames
    clips = read_clips(ix.path, 0, len(ix))
    paths = {"A": va, "G": fg}
    for r in range(len(ix)):
        with FrameSource.open(paths[cols["case_id"][r]], missing_frames="hold") as src:
            got = src.read(ix.frame_indices[r])
            clip = preprocess_frames(np.stack([got[int(i)] for i in ix.frame_indices[r]]), (60, 80))
        if cols["view"][r] > 0:
            clip = aug.apply_view(clip, KP, json.loads(cols["aug"][r]), frame_size=(H, W))[0]
        np.testing.assert_array_equal(clips[r], clip, err_msg=cols["sample_id"][r])
        np.testing.assert_array_equal(read_clips(ix.path, r, r + 1)[0], clip)
    # Any range, and slice semantics as the old clips dataset had.
    np.testing.assert_array_equal(read_clips(ix.path, 3, 11), clips[3:11])
    assert read_clips(ix.path, 5, 5).shape == (0, 4, 60, 80, 3)
    np.testing.assert_array_equal(read_clips(ix.path, len(ix) - 2, len(ix) + 5), clips[-2:])


def test_old_or_unknown_layout_is_refused(four_sources, tmp_path):
    manifest, _ = four_sources
    out = tmp_path / "s.h5"
    decode_manifest(manifest, out, tiny_params())
    with h5py.File(out, "a") as f:
        f.attrs["layout"] = "frames/999"
    with pytest.raises(ValueError, match=r"s\.h5.*layout 'frames/999'.*re-run decode"):
        read_clips(out, 0, 1)
    old = tmp_path / "old.h5"
    with h5py.File(old, "w") as f:  # the previous layout: clips per sample, no layout attribute
        f["clips"] = np.zeros((2, 4, 60, 80, 3), np.uint8)
    from affordtissue.pipeline.embed import _samples_info

    for reader in (lambda: read_clips(old, 0, 1), lambda: load_index(old, TARGETS), lambda: _samples_info(old)):
        with pytest.raises(ValueError, match=r"old\.h5.*old per-sample `clips` layout.*re-run decode"):
            reader()


def test_resize_threads_change_no_byte(four_sources, tmp_path, monkeypatch):
    """The resize pool (machines with more than 2 cores) writes the same file as the caller's
    thread resizing (2 cores)."""
    import affordtissue.pipeline.decode as decode_mod

    manifest, _ = four_sources
    for n in (1, 3):
        monkeypatch.setattr(decode_mod, "RESIZE_THREADS", n)
        decode_manifest(manifest, tmp_path / f"t{n}.h5", tiny_params())
    assert (tmp_path / "t1.h5").read_bytes() == (tmp_path / "t3.h5").read_bytes()
    # A filtered `frames` (FRAMES_FILTER measured not to pay, docs/benchmarks.md) reads the same.
    from affordtissue.data import samples as samples_mod

    monkeypatch.setattr(samples_mod, "FRAMES_FILTER", "lzf")
    decode_manifest(manifest, tmp_path / "lzf.h5", tiny_params())
    with h5py.File(tmp_path / "lzf.h5") as f:
        assert f["frames"].compression == "lzf"
    np.testing.assert_array_equal(read_clips(tmp_path / "lzf.h5", 0, 22), read_clips(tmp_path / "t1.h5", 0, 22))
