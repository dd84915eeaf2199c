"""The CholecT50 importer: on the shared real sample (VID70, frames 612-634 at 1 fps, 612x344), on
the three development videos (VID68, VID70, VID73) and on label files made here."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import repo_params

from affordtissue.cli import main as cli_main
from affordtissue.config import apply_overrides, section
from affordtissue.constants import PAIRS
from affordtissue.data.importers.cholect50 import (
    action_onsets,
    import_cholect50,
    read_label_file,
)
from affordtissue.data.manifest import load_manifest
from affordtissue.data.samples import load_index, read_clips
from affordtissue.pipeline.decode import decode_manifest


def settings(**over) -> dict:
    """read_cholect50's settings from params.yaml (importer.cholect50, its vocabulary), the
    sparse folders held, with `over`."""
    from affordtissue.config import load_params

    p = load_params(Path(__file__).resolve().parents[1] / "params.yaml")
    c = p.importer.cholect50
    return {"anticipation_s": c.anticipation_s, "quiet_s": c.quiet_s, "missing_frames": "hold", "splits": {},
            "on_bad_label_file": c.on_bad_label_file, "tools": p.importer.tool_names(),
            "actions": p.importer.action_names(), "concurrent": False, **over}

SHARED = Path(__file__).resolve().parents[2] / "shared" / "realdata"  # beside the checkout
SAMPLE, DEV = SHARED / "cholect50-sample", SHARED / "cholect50-dev"
needs_sample = pytest.mark.skipif(not (SAMPLE / "VID70" / "VID70.json").exists(),
                                  reason="CholecT50 sample not present (../shared/realdata/cholect50-sample)")
needs_dev = pytest.mark.skipif(not (DEV / "labels" / "VID70.json").exists(),
                               reason="CholecT50 development videos not present (../shared/realdata/cholect50-dev)")

# The sample's labels (rows: [triplet, instrument, conf, bx, by, bw, bh, verb, target, ...];
# instrument 3 = scissors, verb 5 = cut): scissors cut the cystic duct (triplet 69) from 612, the
# cystic artery (68) from 621 and a blood vessel (67) from 630 with no gap: one cut that started
# at 612, the first frame on disk, so it has no pre-action frame. A change of target is no onset.


@needs_sample
def test_the_sample_holds_no_onset_with_frames_before_it(tmp_path):
    lf = read_label_file(SAMPLE / "VID70" / "VID70.json")
    cuts = [o.frame for o in action_onsets(lf.frames, 15) if (o.instrument, o.verb) == (3, 5)]
    assert 612 in cuts and not {621, 630} & set(cuts)
    with pytest.raises(ValueError, match="no events found") as e:
        import_cholect50(SAMPLE / "VID70" / "VID70.json", SAMPLE, tmp_path / "manifest.csv", **settings(anticipation_s=5))
    assert '"no_pre_action_on_disk": ' in str(e.value) and not (tmp_path / "manifest.csv").exists()


# Worked out by hand from the development set's VID70.json (612x344): grasper (0) grasp (0) of the
# gallbladder, triplet 10, first labelled at 177 (nothing of grasper-grasp in the 15 s before),
# then at 178, 179, 182, 183, 186, 188-190: gaps under the quiet time, one action, one event.
# Box at 177: x 0.17974*612 = 110, y 0.31977*344 = 110, w 0.30392*612 = 186, h 0.42151*344 = 145.
@needs_dev
def test_dev_event_by_hand(tmp_path):
    summary = import_cholect50(DEV / "labels" / "VID70.json", DEV / "videos", tmp_path / "m.csv", **settings(anticipation_s=5))
    events = load_manifest(tmp_path / "m.csv", root=DEV / "videos")   # passes the validator
    grasps = [e for e in events if (e.tool, e.action) == ("grasper", "grasp") and 170 <= e.onset_frame <= 200]
    assert [(e.event_id, e.onset_frame, e.first_frame) for e in grasps] == [("VID70-000177-grasp-grasper-t10", 177, 172)]
    np.testing.assert_allclose(grasps[0].keypoints, [[110, 110], [296, 110], [296, 255], [110, 255]], atol=0.5)
    e = grasps[0]
    assert (e.case_id, e.source, e.fps, e.width, e.height, e.annot_frame) == ("VID70", "cholect50", 1.0, 612, 344, 177)
    assert summary["quiet_s"] == 15.0 and summary["events"] == len(events)


@needs_dev
def test_no_event_can_see_a_label_of_its_own_action(tmp_path):
    """On the whole development set (sparse folders: a missing frame shows the last earlier one):
    no frame shown in an event's quiet time before its onset carries a label of its instrument and
    verb, so neither its pre-action range nor its context frames (up to 10 s before the range) do."""
    import_cholect50(DEV / "labels", DEV / "videos", tmp_path / "m.csv", **settings(anticipation_s=5, quiet_s=15))
    events = load_manifest(tmp_path / "m.csv", root=DEV / "videos")
    labels = {v: read_label_file(DEV / "labels" / f"{v}.json") for v in ("VID68", "VID70", "VID73")}
    ids = {"grasper": 0, "hook": 2, "scissors": 3, "clipper": 4, "grasp": 0, "dissect": 2, "clip": 4, "cut": 5}
    seen = []
    for e in events:
        lf = labels[e.case_id]
        on_disk = sorted(int(p.stem) for p in (DEV / "videos" / e.case_id).glob("*.png"))
        shown = {max([d for d in on_disk if d <= f], default=f) for f in range(e.onset_frame - 15, e.onset_frame)}
        for f in sorted(shown):
            if any((int(r[1]), int(r[7])) == (ids[e.tool], ids[e.action]) for r in lf.frames.get(f, [])):
                seen.append((e.event_id, f))
    assert len(events) >= 25 and not seen
    assert {e.case_id for e in events} == {"VID68", "VID70", "VID73"}


@needs_dev
def test_concurrent_events_are_every_labelled_row_of_train_videos(tmp_path):
    """importer.concurrent: one event per label row of a pair on a frame on disk, its target that
    frame and its tip box, its onset the action's; the test video gives none; the onset events
    are those of the import without them."""
    split = {"VID68": "train", "VID70": "train", "VID73": "test"}
    import_cholect50(DEV / "labels", DEV / "videos", tmp_path / "a.csv", **settings(anticipation_s=5, splits=split))
    import_cholect50(DEV / "labels", DEV / "videos", tmp_path / "b.csv",
                     **settings(anticipation_s=5, splits=split, concurrent=True))
    plain = load_manifest(tmp_path / "a.csv", root=DEV / "videos")
    both = load_manifest(tmp_path / "b.csv", root=DEV / "videos")
    assert [e for e in both if e.kind == "onset"] == plain
    conc = [e for e in both if e.kind == "concurrent"]
    assert {e.case_id for e in conc} == {"VID68", "VID70"} and all(e.split == "train" for e in conc)
    ids = {"grasper": 0, "hook": 2, "scissors": 3, "clipper": 4, "grasp": 0, "dissect": 2, "clip": 4, "cut": 5}
    want = 0
    for v in ("VID68", "VID70"):
        lf = read_label_file(DEV / "labels" / f"{v}.json")
        on_disk = {int(p.stem) for p in (DEV / "videos" / v).glob("*.png")}
        pairs = {(ids[t], ids[a]) for a, t in PAIRS}
        want += sum(1 for f, rows in lf.frames.items() if f in on_disk for r in rows
                    if (int(r[1]), int(r[7])) in pairs and min(r[3:7]) >= 0 and int(r[0]) >= 0)
    assert len(conc) == want > 100
    onsets = set()
    for v in ("VID68", "VID70"):
        lf = read_label_file(DEV / "labels" / f"{v}.json")
        on_disk = sorted(int(p.stem) for p in (DEV / "videos" / v).glob("*.png"))
        onsets |= {(v, on.instrument, on.verb, on.frame) for on in action_onsets(lf.frames, 15, on_disk)}
    for e in conc:
        assert e.first_frame == e.last_frame == e.annot_frame >= e.onset_frame
        assert (e.case_id, ids[e.tool], ids[e.action], e.onset_frame) in onsets


@needs_dev
def test_quiet_time_shorter_than_the_anticipation_window_is_refused(tmp_path):
    with pytest.raises(ValueError, match="quiet_s 3 is shorter than anticipation_s 5"):
        import_cholect50(DEV / "labels", DEV / "videos", tmp_path / "m.csv", **settings(anticipation_s=5, quiet_s=3))
    assert not (tmp_path / "m.csv").exists()


@needs_dev
def test_decode_runs_on_the_import(tmp_path):
    import_cholect50(DEV / "labels" / "VID70.json", DEV / "videos", tmp_path / "manifest.csv", **settings(anticipation_s=5))
    params = apply_overrides(repo_params(), {
        "clip.frames": 4, "clip.stride": 2, "clip.px": [48, 84], "targets.px": [24, 42],
        "sampling.train_frames": 3, "sampling.val_frames": 2, "sampling.eval_frames": 4,
        "sampling.min_pre_action": 5, "augment.views": 1, "decode.missing_frames": "hold"})
    n = len(load_manifest(tmp_path / "manifest.csv", root=DEV / "videos"))
    counts = decode_manifest(tmp_path / "manifest.csv", tmp_path / "samples.h5", params, root=DEV / "videos")
    ix = load_index(tmp_path / "samples.h5", section(params, "targets"))
    assert counts["events"]["train"] == n and len(ix) == n * 3 * 2   # one case: all train
    assert set(ix.columns["source"]) == {"cholect50"} and (ix.frame_size == [344, 612]).all()
    clips = read_clips(ix.path, 0, len(ix))
    on_disk = sorted(int(p.stem) for p in (DEV / "videos" / "VID70").glob("*.png"))
    for r in np.flatnonzero(ix.columns["view"] == 0)[:12]:
        t0 = int(ix.columns["t0"][r])
        shown = max(f for f in on_disk if f <= t0)                        # sparse folder: held frame
        frame = cv2.cvtColor(cv2.imread(str(DEV / "videos" / "VID70" / f"{shown:06d}.png")), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(clips[r, -1], cv2.resize(frame, (84, 48), interpolation=cv2.INTER_AREA))


@needs_dev
def test_cli(tmp_path, capsys):
    rc = cli_main(["import-cholect50", "--labels", str(DEV / "labels" / "VID70.json"), "--frames-root",
                   str(DEV / "videos"), "--missing-frames", "hold", "--out", str(tmp_path / "m.csv"), "--anticipation-s", "5", "--quiet-s", "15"])
    out = capsys.readouterr().out
    assert rc == 0 and "grasp-grasper" in out and "unmapped:grasper-retract" in out and "action onsets" in out
    rc = cli_main(["import-cholect50", "--labels", str(DEV / "labels" / "VID70.json"), "--frames-root", str(tmp_path),
                   "--out", str(tmp_path / "none.csv")])
    assert rc == 2 and not (tmp_path / "none.csv").exists()
    assert "import-cholect50: error: no events found" in capsys.readouterr().err
    rc = cli_main(["import-cholect50", "--labels", str(DEV / "labels" / "VID70.json"), "--frames-root",
                   str(DEV / "videos"), "--missing-frames", "hold", "--out", str(tmp_path / "s.csv"), "--split", "VID70=test"])
    assert rc == 0 and {e.split for e in load_manifest(tmp_path / "s.csv", root=DEV / "videos")} == {"test"}
    assert cli_main(["import-cholect50", "--labels", str(DEV / "labels" / "VID70.json"), "--frames-root",
                     str(DEV / "videos"), "--missing-frames", "hold", "--out", str(tmp_path / "x.csv"), "--split", "VID70=holdout"]) == 2
    assert "unknown splits {'VID70': 'holdout'}" in capsys.readouterr().err


def _row(triplet, instrument, verb, target, box=(0.1, 0.1, 0.2, 0.2)):
    return [triplet, instrument, 1.0, *box, verb, target, 1.0, -1, -1, -1, -1, 2]


def test_onsets_continue_across_short_gaps_and_ignore_target_changes():
    a, b = (0.1, 0.1, 0.1, 0.1), (0.7, 0.1, 0.1, 0.1)
    frames = {
        10: [_row(7, 0, 0, 0, a), _row(7, 0, 0, 0, b)],    # two graspers start grasping: two onsets
        13: [_row(8, 0, 0, 1, a)],                          # 3 s gap, another target: the same grasp
        15: [_row(-1, -1, -1, -1, (-1, -1, -1, -1))],       # null row ignored
        20: [_row(7, 0, 0, 0, a), _row(60, 2, 2, 0, b)],    # 7 s quiet: grasp again; hook starts
        21: [_row(60, 2, 2, 0, b)],
    }
    got = [(o.frame, o.instrument, o.verb, o.row[3]) for o in action_onsets(frames, quiet=5)]
    assert got == [(10, 0, 0, 0.1), (10, 0, 0, 0.7), (20, 0, 0, 0.1), (20, 2, 2, 0.7)]
    assert [o.frame for o in action_onsets(frames, quiet=7)] == [10, 10, 20]   # gap 7 is not > 7


def test_synthetic_labels_skips_and_clipping(tmp_path):
    frames = tmp_path / "VID01" / "frames"
    frames.mkdir(parents=True)
    for i in range(100, 110):
        cv2.imwrite(str(frames / f"{i:06d}.png"), np.zeros((40, 80, 3), np.uint8))
    ann = {
        # hook dissect (triplet 60) from 104: box runs past the right edge -> clipped to 80 px
        **{str(f): [_row(60, 2, 2, 0, (0.9, 0.5, 0.3, 0.25))] for f in range(104, 108)},
        # clipper clip (triplet 78) from 106 without a tip box
        **{str(f): [_row(78, 4, 4, 3, (-1, -1, -1, -1))] for f in (106,)},
        # labels far past the frames on disk: counted, never a crash
        "500": [_row(60, 2, 2, 0)], "501": [_row(60, 2, 2, 0)],
        # bipolar coagulate: not one of the six pairs
        "108": [_row(28, 1, 3, 0)],
    }
    ann["106"] = ann["106"] + [_row(60, 2, 2, 0, (0.9, 0.5, 0.3, 0.25))]
    (tmp_path / "VID01.json").write_text(json.dumps({"video": 1, "fps": 1, "annotations": ann}))
    s = import_cholect50(tmp_path / "VID01.json", tmp_path, tmp_path / "m.csv", **settings(anticipation_s=3))
    (ev,) = load_manifest(tmp_path / "m.csv", root=tmp_path)
    assert (ev.event_id, ev.onset_frame, ev.first_frame, ev.width, ev.height) == ("VID01-000104-dissect-hook-t60", 104, 101, 80, 40)
    np.testing.assert_allclose(ev.keypoints, [[72, 20], [80, 20], [80, 30], [72, 30]])
    assert s["skipped"] == {"no_tip_box": 1, "no_pre_action_on_disk": 1, "unmapped:bipolar-coagulate": 1}
    assert s["label_frames_not_on_disk"] == 2


def _frames_and_labels(tmp_path, ann=None, **doc):
    """VID01: ten frames on disk (100-109) and a label file with a hook-dissect onset at 104."""
    frames = tmp_path / "VID01" / "frames"
    frames.mkdir(parents=True, exist_ok=True)
    for i in range(100, 110):
        cv2.imwrite(str(frames / f"{i:06d}.png"), np.zeros((40, 80, 3), np.uint8))
    ann = ann or {str(f): [_row(60, 2, 2, 0, (0.4, 0.4, 0.2, 0.2))] for f in range(104, 108)}
    labels = tmp_path / "labels"
    labels.mkdir(exist_ok=True)
    (labels / "VID01.json").write_text(json.dumps({"video": 1, "fps": 1, "annotations": ann, **doc}))
    return labels


# Each case below was silent or a raw traceback before the importer was strict.
def test_a_malformed_label_file_in_a_folder_is_named_or_a_counted_skip(tmp_path):
    from affordtissue.data.importers.cholect50 import read_cholect50

    labels = _frames_and_labels(tmp_path)
    (labels / "VID02.json").write_text('{"video": 2, "fps": 1, "annotations": {"5": [[1, 2, 3]]}}')
    with pytest.raises(ValueError, match=r"VID02.json: frame 5 label row 0: 3 values, expected 15"):
        read_cholect50(labels, tmp_path, **settings(anticipation_s=3))
    got = read_cholect50(labels, tmp_path, **settings(anticipation_s=3, on_bad_label_file="skip"))
    assert list(got.summary["label_files_skipped"]) == [str(labels / "VID02.json")] and len(got.events) == 1
    (labels / "VID01.json").unlink()
    with pytest.raises(ValueError, match=r"no CholecT50 label files in .* \(1 skipped as bad\)"):
        read_cholect50(labels, tmp_path, **settings(anticipation_s=3, on_bad_label_file="skip"))


@pytest.mark.parametrize("doc,message", [
    ({"fps": 0}, "field 'fps' = 0: expected the labels' positive frame rate"),
    ({"fps": None}, "field 'fps' = None"),
    ({"annotations": {"104": [[60, 2, 1.0, 0.4, 0.4, 0.2, 0.2, 2, 0, 1.0, -1, -1, -1, -1]]}},
     "frame 104 label row 0: 14 values, expected 15"),
    ({"annotations": {"104": [[60, 2, 1.0, None, 0.4, 0.2, 0.2, 2, 0, 1.0, -1, -1, -1, -1, 2]]}},
     "frame 104 label row 0 value 3: None is not a finite number"),
    ({"annotations": {"x7": []}}, "annotation key 'x7' is not a frame number"),
])
def test_bad_label_values_are_errors_naming_file_frame_and_field(tmp_path, doc, message):
    from affordtissue.data.importers.cholect50 import read_cholect50

    labels = _frames_and_labels(tmp_path, **doc)
    with pytest.raises(ValueError, match=re.escape(message)):
        read_cholect50(labels, tmp_path, **settings(anticipation_s=3))


def test_splits_naming_an_unlabelled_video_and_a_failed_import_keep_the_previous_manifest(tmp_path):
    labels = _frames_and_labels(tmp_path)
    out = tmp_path / "m.csv"
    import_cholect50(labels, tmp_path, out, **settings(anticipation_s=3, splits={"VID01": "test"}))
    before = out.read_bytes()
    with pytest.raises(ValueError, match=r"splits name \['VID99'\], which no label file labels \(videos: \['VID01'\]\)"):
        import_cholect50(labels, tmp_path, out, **settings(anticipation_s=3, splits={"VID01": "test", "VID99": "test"}))
    (labels / "VID01.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a readable CholecT50 label file"):
        import_cholect50(labels, tmp_path, out, **settings(anticipation_s=3))
    assert out.read_bytes() == before and [p.name for p in tmp_path.iterdir() if p.name.startswith(".m.csv")] == []


def test_non_finite_importer_settings_are_refused_by_params(tmp_path, capsys):
    import yaml

    params = repo_params()
    params["importer"]["cholect50"]["quiet_s"] = float("nan")
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    rc = cli_main(["import-cholect50", "--params", str(tmp_path / "params.yaml"), "--labels", str(tmp_path),
                   "--frames-root", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "importer.cholect50.quiet_s = nan: expected a finite number" in err[0]


def test_tool_positions_are_the_tip_box_centres_of_every_verb(tmp_path):
    """lovo's "tool now" reference: per mapped instrument and labelled frame, its tip box's centre
    as fractions of the frame (two rows: their mean), any verb; unmapped instruments and rows
    without a box are left out."""
    from affordtissue.data.importers.cholect50 import tool_positions

    ann = {"5": [_row(7, 0, 1, 0, (0.1, 0.2, 0.2, 0.4)), _row(7, 0, 0, 0, (0.5, 0.2, 0.2, 0.4))],  # grasper x2
           "6": [_row(60, 2, 2, 0, (0.6, 0.6, 0.2, 0.2)), _row(28, 1, 3, 0, (0.0, 0.0, 0.5, 0.5))],  # hook; bipolar
           "7": [_row(60, 2, 2, 0, (-1, -1, -1, -1))]}                                              # no box
    (tmp_path / "VID01.json").write_text(json.dumps({"video": 1, "fps": 1, "annotations": ann}))
    got = tool_positions(tmp_path, settings()["tools"])
    assert set(got) == {"VID01"} and set(got["VID01"]) == {"grasper", "hook"}
    assert got["VID01"]["grasper"] == {5: pytest.approx((0.4, 0.4))}
    assert got["VID01"]["hook"] == {6: pytest.approx((0.7, 0.7))}
