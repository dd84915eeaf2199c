"""The CholecT50 importer on the shared real sample (VID70, frames 612-634 at 1 fps, 612x344)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from affordtissue.cli import main as cli_main
from affordtissue.config import apply_overrides, section
from affordtissue.data.importers.cholect50 import import_cholect50, instance_runs
from affordtissue.data.manifest import load_manifest
from affordtissue.data.samples import load_index, read_clips
from affordtissue.pipeline.decode import decode_manifest

from conftest import repo_params

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "cholect50-sample"  # beside the checkout
needs_sample = pytest.mark.skipif(not (SAMPLE / "VID70" / "VID70.json").exists(),
                                  reason="CholecT50 sample not present")

# Worked out by hand from VID70.json (rows: [triplet, instrument, conf, bx, by, bw, bh, verb,
# target, ...]; instrument 3 = scissors, verb 5 = cut; boxes x 612 / y 344 px):
#  612-620: [69, 3, 1.0, ..., 5, 2, ...] scissors,cut,cystic_duct: onset 612 = first frame on
#           disk, so no pre-action frame -> skipped (no_pre_action_on_disk)
#  621-629: [68, 3, 1.0, 0.565359477124183, 0.3226744186046512, 0.2826797385620915,
#           0.4011627906976744, 5, 3, ...] scissors,cut,cystic_artery at onset 621:
#           box x 0.5654*612 = 346, y 0.3227*344 = 111, w 173, h 138; first = max(612, 621-5)
#  630-634: [67, 3, 1.0, 0.5571895424836601, 0.39825581395348836, 0.27450980392156865,
#           0.3808139534883721, 5, 5, ...] scissors,cut,blood_vessel at onset 630:
#           box x 341, y 137, w 168, h 131; first = max(612, 630-5)
#  612-620, 622: [17, 0, ..., 1, 0, ...] grasper,retract,gallbladder -> unmapped:grasper-retract
EXPECTED = [
    # event_id, onset, first_frame, keypoints
    ("VID70-000621-cut-scissors-t68", 621, 616, [[346, 111], [519, 111], [519, 249], [346, 249]]),
    ("VID70-000630-cut-scissors-t67", 630, 625, [[341, 137], [509, 137], [509, 268], [341, 268]]),
]


@needs_sample
def test_sample_events_by_hand(tmp_path):
    summary = import_cholect50(SAMPLE / "VID70" / "VID70.json", SAMPLE, tmp_path / "manifest.csv", anticipation_s=5)
    events = load_manifest(tmp_path / "manifest.csv", root=SAMPLE)  # passes the validator
    got = [(e.event_id, e.onset_frame, e.first_frame, [list(p) for p in e.keypoints]) for e in events]
    assert got == [(i, o, f, [[float(x), float(y)] for x, y in kp]) for i, o, f, kp in EXPECTED]
    for e in events:
        assert (e.case_id, e.source, e.fps, e.width, e.height) == ("VID70", "cholect50", 1.0, 612, 344)
        assert (e.tool, e.action, e.annot_frame, e.track) == ("scissors", "cut", e.onset_frame, "")
        assert Path(e.video) == (SAMPLE / "VID70" / "frames").resolve()
        assert all(0 <= x <= e.width and 0 <= y <= e.height for x, y in e.keypoints)
    assert summary["events"] == 2 and summary["events_per_pair"]["cut-scissors"] == 2
    assert sum(summary["events_per_pair"].values()) == 2
    assert summary["skipped"]["unmapped:grasper-retract"] >= 1
    assert summary["skipped"]["no_pre_action_on_disk"] >= 1   # the 612 cut, and runs off disk
    assert summary["label_frames"] == 164 and summary["label_frames_not_on_disk"] == 164 - 23


@needs_sample
def test_anticipation_window_and_folder_argument(tmp_path):
    # Two seconds of anticipation; labels given as a folder, frames root as the video folder.
    summary = import_cholect50([SAMPLE], SAMPLE, tmp_path / "m.csv", anticipation_s=2)
    assert [(e.onset_frame, e.first_frame) for e in load_manifest(tmp_path / "m.csv", root=SAMPLE)] == [(621, 619), (630, 628)]
    assert summary["anticipation_s"] == 2


@needs_sample
def test_decode_runs_on_the_import(tmp_path):
    import_cholect50(SAMPLE, SAMPLE, tmp_path / "manifest.csv", anticipation_s=5)
    params = apply_overrides(repo_params(), {
        "clip.frames": 4, "clip.stride": 2, "clip.size": [48, 84], "targets.size": [24, 42],
        "sampling.train_frames": 3, "sampling.val_frames": 2, "sampling.eval_frames": 4,
        "sampling.min_pre_action": 5, "augment.views": 1})
    counts = decode_manifest(tmp_path / "manifest.csv", tmp_path / "samples.h5", params, root=SAMPLE)
    ix = load_index(tmp_path / "samples.h5", section(params, "targets"))
    assert counts["events"]["train"] == 2 and len(ix) == 2 * 3 * 2   # one case: all train
    assert set(ix.columns["source"]) == {"cholect50"} and (ix.frame_size == [344, 612]).all()
    clips = read_clips(ix.path, 0, len(ix))
    for r in np.flatnonzero(ix.columns["view"] == 0):
        t0 = int(ix.columns["t0"][r])
        idx = [max(t0 - k, 612) for k in (6, 4, 2, 0)]                  # padded at the folder start
        assert ix.frame_indices[r].tolist() == idx
        frame = cv2.cvtColor(cv2.imread(str(SAMPLE / "VID70" / "frames" / f"{t0:06d}.png")), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(clips[r, -1], cv2.resize(frame, (84, 48), interpolation=cv2.INTER_AREA))


@needs_sample
def test_cli(tmp_path, capsys):
    rc = cli_main(["import-cholect50", "--labels", str(SAMPLE / "VID70"), "--frames-root", str(SAMPLE),
                   "--out", str(tmp_path / "m.csv"), "--anticipation-s", "5"])
    out = capsys.readouterr().out
    assert rc == 0 and "2 events" in out and "cut-scissors" in out and "unmapped:grasper-retract" in out
    rc = cli_main(["import-cholect50", "--labels", str(SAMPLE / "VID70"), "--frames-root", str(tmp_path),
                   "--out", str(tmp_path / "none.csv")])
    assert rc == 2 and not (tmp_path / "none.csv").exists()
    assert "import-cholect50: error: no events found" in capsys.readouterr().err
    rc = cli_main(["import-cholect50", "--labels", str(SAMPLE / "VID70"), "--frames-root", str(SAMPLE),
                   "--out", str(tmp_path / "s.csv"), "--split", "VID70=test"])
    assert rc == 0 and {e.split for e in load_manifest(tmp_path / "s.csv", root=SAMPLE)} == {"test"}
    assert cli_main(["import-cholect50", "--labels", str(SAMPLE / "VID70"), "--frames-root", str(SAMPLE),
                     "--out", str(tmp_path / "x.csv"), "--split", "VID70=holdout"]) == 2
    assert "unknown splits {'VID70': 'holdout'}" in capsys.readouterr().err


def _row(triplet, instrument, verb, target, box=(0.1, 0.1, 0.2, 0.2)):
    return [triplet, instrument, 1.0, *box, verb, target, 1.0, -1, -1, -1, -1, 2]


def test_instance_runs_link_by_box_and_break_on_gaps():
    left, right = (0.1, 0.1, 0.1, 0.1), (0.7, 0.1, 0.1, 0.1)
    frames = {
        10: [_row(7, 0, 0, 0, left), _row(7, 0, 0, 0, right)],       # two graspers grasp gallbladder
        11: [_row(7, 0, 0, 0, (0.72, 0.1, 0.1, 0.1)), _row(7, 0, 0, 0, (0.12, 0.1, 0.1, 0.1))],  # rows swapped
        12: [_row(7, 0, 0, 0, left)],
        14: [_row(7, 0, 0, 0, left)],                                   # frame 13 unlabelled: new run
        15: [_row(-1, -1, -1, -1, (-1, -1, -1, -1))],                    # null row ignored
    }
    runs = instance_runs(frames)
    spans = sorted((r.frames[0], r.frames[-1], round(r.boxes[0][0], 2)) for r in runs)
    assert spans == [(10, 11, 0.7), (10, 12, 0.1), (14, 14, 0.1)]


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
    s = import_cholect50(tmp_path / "VID01.json", tmp_path, tmp_path / "m.csv", anticipation_s=3)
    (ev,) = load_manifest(tmp_path / "m.csv", root=tmp_path)
    assert (ev.event_id, ev.onset_frame, ev.first_frame, ev.width, ev.height) == ("VID01-000104-dissect-hook-t60", 104, 101, 80, 40)
    np.testing.assert_allclose(ev.keypoints, [[72, 20], [80, 20], [80, 30], [72, 30]])
    assert s["skipped"] == {"no_tip_box": 1, "no_pre_action_on_disk": 1, "unmapped:bipolar-coagulate": 1}
    assert s["label_frames_not_on_disk"] == 2
