"""Faults at the decode stage's inputs: paths outside the data root, annotated frames past a
video's real end, temporary files of a killed run, and gaps in frame folders."""

from __future__ import annotations

import csv
import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import yaml
from test_decode import TARGETS, event, textured, tiny_params, write_folder, write_mp4

from affordtissue.cli import main as cli_main
from affordtissue.data.manifest import ManifestError, load_manifest, write_manifest
from affordtissue.data.samples import load_index, read_clips
from affordtissue.data.sampling import context_indices
from affordtissue.io.atomic import stale_temps
from affordtissue.io.video import FrameSource, VideoReadError, scan_frame_folder
from affordtissue.pipeline.decode import decode_manifest

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "cholect50-dev"  # beside the checkout


def rgb(i: int, seed: int = 0) -> np.ndarray:
    return cv2.cvtColor(textured(i, seed), cv2.COLOR_BGR2RGB)


# ---------------------------------------------------------------------------------------------
# Paths inside the data root


def _csv_with_video(tmp_path: Path, video: str, track: str = "") -> Path:
    """A one-row manifest at tmp_path/root/manifest.csv whose video field is `video` as given."""
    root = tmp_path / "root"
    root.mkdir(exist_ok=True)
    inside = write_mp4(root / "v.mp4", 40)
    write_manifest([event(inside, "e1", 35, 20, "test")], root / "manifest.csv")
    with open(root / "manifest.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    rows[0]["video"], rows[0]["track"] = video, track
    with open(root / "manifest.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return root / "manifest.csv"


def test_absolute_video_outside_root_is_refused(tmp_path):
    outside = write_mp4(tmp_path / "elsewhere.mp4", 40)
    m = _csv_with_video(tmp_path, str(outside))
    with pytest.raises(ManifestError) as info:
        load_manifest(m)
    msg = str(info.value)
    assert msg.startswith(f"{m}: row 2 (event 'e1') field video: {outside} resolves outside")
    assert "put the videos under it" in msg
    # With data.root given, the message names it as given.
    with pytest.raises(ManifestError, match=r"field video: .*elsewhere\.mp4 resolves outside data\.root "
                                            + str(tmp_path / "root").replace("/", r"\/")):
        load_manifest(m, root=tmp_path / "root")
    # An absolute path inside the root is fine.
    (tmp_path / "root" / "manifest.csv").write_text(
        (tmp_path / "root" / "manifest.csv").read_text().replace(str(outside), str(tmp_path / "root" / "v.mp4")))
    assert load_manifest(m)[0].video == str((tmp_path / "root" / "v.mp4").resolve())


def test_dotdot_and_symlink_outside_root_are_refused(tmp_path):
    write_mp4(tmp_path / "elsewhere.mp4", 40)
    m = _csv_with_video(tmp_path, "../elsewhere.mp4")
    with pytest.raises(ManifestError, match=r"row 2 \(event 'e1'\) field video: \.\./elsewhere\.mp4 resolves "
                                            r"outside the manifest's folder .*\(it resolves to .*elsewhere\.mp4\)"):
        load_manifest(m)
    # A symlink inside the root to a file outside it: resolved and refused too.
    os.symlink(tmp_path / "elsewhere.mp4", tmp_path / "root" / "link.mp4")
    m = _csv_with_video(tmp_path, "link.mp4")
    with pytest.raises(ManifestError, match=r"field video: link\.mp4 resolves outside .* \(it resolves to "):
        load_manifest(m)
    # A `..` that stays inside the root is fine.
    (tmp_path / "root" / "sub").mkdir()
    m = _csv_with_video(tmp_path, "sub/../v.mp4")
    assert Path(load_manifest(m)[0].video) == (tmp_path / "root" / "v.mp4").resolve()


def test_track_outside_root_is_refused(tmp_path):
    np.save(tmp_path / "track.npy", np.zeros((40, 4, 2), np.float32))
    m = _csv_with_video(tmp_path, "v.mp4", track=str(tmp_path / "track.npy"))
    with pytest.raises(ManifestError, match=r"row 2 \(event 'e1'\) field track: .*track\.npy resolves outside "
                                            r".*; put the tracks under it"):
        load_manifest(m)


def test_root_wider_than_the_manifest_folder(tmp_path, capsys):
    # Manifest in root/manifests/, videos in root/videos/: refused by default, fine with root.
    (tmp_path / "root" / "videos").mkdir(parents=True)
    video = write_mp4(tmp_path / "root" / "videos" / "v.mp4", 40)
    (tmp_path / "root" / "manifests").mkdir()
    m = tmp_path / "root" / "manifests" / "m.csv"
    write_manifest([event(video, "e1", 35, 20, "test")], m)
    with pytest.raises(ManifestError, match="resolves outside the manifest's folder"):
        load_manifest(m)
    assert len(load_manifest(m, root=tmp_path / "root")) == 1
    with pytest.raises(ManifestError, match="data.root .* is not a folder"):
        load_manifest(m, root=tmp_path / "nope")
    # The CLI takes the root from params data.root.
    params = tiny_params()
    params["data"]["root"] = str(tmp_path / "root")
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    out = tmp_path / "out" / "samples.h5"
    assert cli_main(["decode", "--params", str(tmp_path / "params.yaml"), "--manifest", str(m), "--out", str(out)]) == 0
    assert len(load_index(out, TARGETS)) == 4
    params["data"]["root"] = str(tmp_path / "root" / "manifests")   # too narrow: refused
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    assert cli_main(["decode", "--params", str(tmp_path / "params.yaml"), "--manifest", str(m), "--out", str(out)]) == 2
    assert "resolves outside data.root" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# Onset and annotated frames against the real end of the video


def test_onset_past_the_real_end_is_an_error_naming_row_and_field(tmp_path):
    good = event(write_mp4(tmp_path / "good.mp4", 40), "g", 35, 20, "test", case="G")
    # 30 real frames; the eval target frames of [10, 35) reach 29 only, so only the onset is past.
    short = write_mp4(tmp_path / "short.mp4", 30)
    write_manifest([good, event(short, "e", 35, 10, "test")], tmp_path / "m.csv")
    with pytest.raises(VideoReadError, match=r"m\.csv: row 3 \(event 'e'\): field onset_frame: frame 35 is past "
                                             r"the last real frame 29 of .*short\.mp4") as info:
        decode_manifest(tmp_path / "m.csv", tmp_path / "s.h5", tiny_params())
    assert "decode.on_bad_video: skip" in str(info.value)
    assert not (tmp_path / "s.h5").exists() and not list(tmp_path.glob(".s.h5.*"))
    # annot_frame too (onset inside, annotated frame past the end).
    ev = event(short, "e", 28, 10, "test")
    write_manifest([good, type(ev)(**{**ev.__dict__, "annot_frame": 30})], tmp_path / "m2.csv")
    with pytest.raises(VideoReadError, match=r"row 3 \(event 'e'\): field annot_frame: frame 30 is past the last real frame 29"):
        decode_manifest(tmp_path / "m2.csv", tmp_path / "s.h5", tiny_params())
    # A frame folder: its last frame on disk.
    folder = write_folder(tmp_path / "frames", range(100, 130))
    write_manifest([good, event(folder, "f", 131, 104, "test")], tmp_path / "m3.csv")
    with pytest.raises(VideoReadError, match=r"row 3 \(event 'f'\): field onset_frame: frame 131 is past the last real frame 129"):
        decode_manifest(tmp_path / "m3.csv", tmp_path / "s.h5", tiny_params())
    # With on_bad_video: skip the video is skipped and counted like other bad videos.
    counts = decode_manifest(tmp_path / "m.csv", tmp_path / "s.h5", tiny_params(**{"decode.on_bad_video": "skip"}))
    assert counts["skipped_bad_videos"] == 1 and counts["skipped_bad_video_events"] == 1
    ix = load_index(tmp_path / "s.h5", TARGETS)
    assert set(ix.columns["event_id"]) == {"g"}
    (skip,) = json.loads(ix.attrs["skipped"])
    assert skip["events"] == ["e"] and "field onset_frame" in skip["detail"]


def test_real_frame_counts_are_recorded(tmp_path):
    # The container may claim any count; the store records where decoding really ended.
    va = write_mp4(tmp_path / "a.mp4", 47)
    fd = write_folder(tmp_path / "d", range(100, 135))
    write_manifest([event(va, "a", 35, 20, "test"), event(fd, "d", 130, 104, "test")], tmp_path / "m.csv")
    counts = decode_manifest(tmp_path / "m.csv", tmp_path / "s.h5", tiny_params())
    with h5py.File(tmp_path / "s.h5") as f:
        videos = json.loads(f.attrs["videos"])
    assert videos == {"a.mp4": {"first_frame": 0, "last_frame": 46, "frames": 47, "missing": 0},
                      "d": {"first_frame": 100, "last_frame": 134, "frames": 35, "missing": 0}}
    assert counts["held_frames"] == 0 and counts["held_samples"] == 0
    with FrameSource.open(va) as src:
        src.read([3])
        assert src.last_index is None and src.end_index() == 46 and src.end_index() == 46


# ---------------------------------------------------------------------------------------------
# Temporary files of a killed run


def test_kill_9_leftover_is_removed_by_the_next_run(tmp_path, caplog):
    good = event(write_mp4(tmp_path / "good.mp4", 40), "g", 35, 20, "test")
    write_manifest([good], tmp_path / "m.csv")
    out = tmp_path / "out" / "samples.h5"
    out.parent.mkdir()
    # A real kill -9 of a process writing the decode stage's output (the one atomic writer).
    code = textwrap.dedent(f"""
        import os, signal
        from affordtissue.io.atomic import replacing
        with replacing({str(out)!r}) as tmp:
            tmp.write_bytes(b"half a store")
            print(tmp, flush=True)
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert proc.returncode == -signal.SIGKILL
    left = Path(proc.stdout.strip())
    assert left.exists() and left.name.startswith(".samples.h5.tmp-")
    other = out.parent / ".other.h5.tmp-abc.h5"             # another output's: not ours to remove
    other.write_bytes(b"x")
    with caplog.at_level(logging.INFO, logger="affordtissue.io.atomic"):
        decode_manifest(tmp_path / "m.csv", out, tiny_params())
    assert not left.exists() and other.exists()
    assert f"removing {left}, left by an interrupted write of {out}" in caplog.text
    assert stale_temps(out) == []
    assert sorted(p.name for p in out.parent.iterdir()) == [".other.h5.tmp-abc.h5", "samples.h5"]


# ---------------------------------------------------------------------------------------------
# Gaps in frame folders


GAPPY = [10, 11, 12, 15, 16, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39]


def test_frame_source_hold_policy_by_hand(tmp_path):
    folder = write_folder(tmp_path / "gappy", GAPPY)
    with pytest.raises(VideoReadError, match=r"gappy: frame 13 is missing .*2 missing after 000012\.png"):
        FrameSource.open(folder)
    with pytest.raises(VideoReadError, match="frame 13 is missing"):
        FrameSource.open(folder, missing_frames="error")
    with pytest.raises(ValueError, match="missing_frames"):
        FrameSource.open(folder, missing_frames="interpolate")
    assert scan_frame_folder(folder, "hold")[0] == GAPPY
    with FrameSource.open(folder, missing_frames="hold") as src:
        assert (src.first_index, src.last_index, src.missing, src.end_index()) == (10, 39, 5, 39)
        got = src.read([5, 12, 13, 14, 15, 17, 19, 20])
        # 13, 14 -> 12; 17, 19 -> 16; 5 is start padding (frame 10), not a held frame.
        for i, j in {5: 10, 12: 12, 13: 12, 14: 12, 15: 15, 17: 16, 19: 16, 20: 20}.items():
            np.testing.assert_array_equal(got[i], rgb(j))
            assert src.source_index(i) == j
        assert src.last_held == 4
        assert src.held([5, 10, 13, 13, 18, 20]) == 3      # repeats count
        assert src.held(context_indices(19, 4, 3, 10)) == 2  # [10, 13, 16, 19]: 13, 19 held; 16 not
        with pytest.raises(VideoReadError, match="frame 40 requested but the folder ends at frame 39"):
            src.read([40])
    with FrameSource.open(write_mp4(tmp_path / "v.mp4", 10), missing_frames="hold") as src:
        assert src.held([1, 2, 3]) == 0 and src.read([2]) and src.last_held == 0


def test_decode_gappy_folder_errors_or_holds(tmp_path):
    folder = write_folder(tmp_path / "gappy", GAPPY)
    write_manifest([event(folder, "e", 38, 13, "test")], tmp_path / "m.csv")
    with pytest.raises(VideoReadError, match=r"gappy: frame 13 is missing") as info:
        decode_manifest(tmp_path / "m.csv", tmp_path / "s.h5", tiny_params())
    assert "m.csv: row 2 (event 'e')" in str(info.value)
    counts = decode_manifest(tmp_path / "m.csv", tmp_path / "s.h5", tiny_params(**{"decode.missing_frames": "hold"}))
    ix = load_index(tmp_path / "s.h5", TARGETS)
    # eval frames of [13, 38), n=4, bias 2: 13 + floor(25 * [.0156, .1406, .3906, .7656]) = 13, 16, 22, 32
    assert ix.columns["t0"].tolist() == [13, 16, 22, 32]
    assert ix.frame_indices.tolist() == [[10, 10, 11, 13], [10, 12, 14, 16], [16, 18, 20, 22], [26, 28, 30, 32]]
    with h5py.File(tmp_path / "s.h5") as f:
        held = f["index"]["held"][:].tolist()
        videos = json.loads(f.attrs["videos"])
    # held: 13 (the target itself) | 14 | 18 | none
    assert held == [1, 1, 1, 0]
    assert counts["held_frames"] == 3 and counts["held_samples"] == 3
    assert videos == {"gappy": {"first_frame": 10, "last_frame": 39, "frames": 25, "missing": 5}}
    clips = read_clips(ix.path, 0, len(ix))
    from affordtissue.io.video import preprocess_frames
    stand_in = {13: 12, 14: 12, 18: 16}
    for r in range(len(ix)):
        ref = np.stack([rgb(stand_in.get(i, i)) for i in ix.frame_indices[r]])
        np.testing.assert_array_equal(clips[r], preprocess_frames(ref, (60, 80)))


def test_hold_without_gaps_changes_no_sample(tmp_path):
    # A gap-free folder and a video: the hold store equals the error store in every dataset;
    # only the params (decode.missing_frames) and the fingerprint made from them differ.
    fd = write_folder(tmp_path / "d", range(100, 135), lambda i: textured(i, 4))
    va = write_mp4(tmp_path / "a.mp4", 60, lambda i: textured(i, 1))
    write_manifest([event(va, "a1", 40, 20, "train", case="A"), event(fd, "d1", 130, 104, "test", case="D")],
                   tmp_path / "m.csv")
    decode_manifest(tmp_path / "m.csv", tmp_path / "e.h5", tiny_params())
    decode_manifest(tmp_path / "m.csv", tmp_path / "h.h5", tiny_params(**{"decode.missing_frames": "hold"}))

    def datasets(path):
        out = {}
        with h5py.File(path) as f:
            f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
            attrs = dict(f.attrs)
        return out, attrs

    (de, ae), (dh, ah) = datasets(tmp_path / "e.h5"), datasets(tmp_path / "h.h5")
    assert sorted(de) == sorted(dh) and "index/held" in de
    for k in de:
        np.testing.assert_array_equal(de[k], dh[k], err_msg=k)
    assert not de["index/held"].any()
    assert {k for k in ae if ae[k] != ah[k]} == {"params", "fingerprint"}
    assert json.loads(ah["params"])["decode"] == {"on_bad_video": "error", "missing_frames": "hold"}
    # And decoding twice gives the same bytes.
    decode_manifest(tmp_path / "m.csv", tmp_path / "h2.h5", tiny_params(**{"decode.missing_frames": "hold"}))
    assert (tmp_path / "h2.h5").read_bytes() == (tmp_path / "h.h5").read_bytes()


@pytest.mark.skipif(not (REALDATA / "videos" / "VID68").is_dir(), reason=f"{REALDATA}/videos/VID68 not present")
def test_real_sparse_cholect50_folder_holds(tmp_path):
    """VID68's sparse 1 fps PNGs: refused with error, decoded with hold, held counts as listed."""
    folder = REALDATA / "videos" / "VID68"
    indices, files = scan_frame_folder(folder, "hold")
    on_disk = set(indices)
    h, w = cv2.imread(str(files[0])).shape[:2]
    # An event whose pre-action range spans gaps: onset at the 12th frame on disk, 20 s before it.
    onset = indices[11]
    first = max(indices[0], onset - 20)
    ev = event(folder, "real", onset, first, "test", fps=1.0, w=w, h=h,
               kp=((10.0, 10.0), (60.0, 10.0), (60.0, 50.0), (10.0, 50.0)))
    write_manifest([ev], tmp_path / "m.csv")
    with pytest.raises(ManifestError, match="resolves outside the manifest's folder"):
        load_manifest(tmp_path / "m.csv")
    with pytest.raises(VideoReadError, match="VID68: frame .* is missing"):
        decode_manifest(tmp_path / "m.csv", tmp_path / "s.h5", tiny_params(**{"sampling.min_pre_action": 2}),
                        root=REALDATA)
    counts = decode_manifest(tmp_path / "m.csv", tmp_path / "s.h5",
                             tiny_params(**{"sampling.min_pre_action": 2, "decode.missing_frames": "hold"}),
                             root=REALDATA)
    with h5py.File(tmp_path / "s.h5") as f:
        held = f["index"]["held"][:]
        frames = f["frame_indices"][:]
    expect = [sum(1 for i in row if indices[0] < i and i not in on_disk) for row in frames]
    assert held.tolist() == expect and counts["held_frames"] == sum(expect) > 0


# ---------------------------------------------------------------------------------------------
# Non-finite numbers: NaN passes every comparison check, so each field is checked for it


def _csv_with(tmp_path: Path, **fields) -> Path:
    """A one-row manifest at tmp_path/root/manifest.csv with `fields` written as given."""
    m = _csv_with_video(tmp_path, "v.mp4")
    with open(m, newline="") as f:
        rows = list(csv.DictReader(f))
    rows[0].update(fields)
    with open(m, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return m


@pytest.mark.parametrize("fieldname,value,said", [
    ("fps", "nan", "not a finite number: 'nan'"),
    ("fps", "inf", "not a finite number: 'inf'"),
    ("onset_frame", "inf", "not a finite number: 'inf'"),
    ("width", "nan", "not a finite number: 'nan'"),
    ("keypoints", "[[NaN, 10], [20, 10], [20, 20], [10, 20]]", "point (nan, 10.0) is not finite"),
    ("keypoints", "[[Infinity, 10], [20, 10], [20, 20], [10, 20]]", "point (inf, 10.0) is not finite"),
])
def test_non_finite_manifest_numbers_are_named(tmp_path, fieldname, value, said):
    m = _csv_with(tmp_path, **{fieldname: value})
    with pytest.raises(ManifestError) as info:
        load_manifest(m)
    assert str(info.value) == f"{m}: row 2: field '{fieldname}': {said}"


def test_a_non_finite_track_is_named_with_its_row_and_frame(tmp_path, capsys):
    root = tmp_path / "root"
    track = np.zeros((40, 4, 2), np.float32) + 10
    track[17, 2, 1] = np.nan
    root.mkdir()
    np.save(root / "t.npy", track)
    m = _csv_with(tmp_path, track="t.npy")
    with pytest.raises(ValueError, match=r"manifest\.csv: row 2 \(event 'e1'\): track .*t\.npy: non-finite "
                                         r"keypoints at frame 17 \(1 frames\)"):
        decode_manifest(m, tmp_path / "s.h5", tiny_params())
    assert not (tmp_path / "s.h5").exists()


def test_a_npz_track_without_the_events_array_is_one_line_not_a_traceback(tmp_path, capsys):
    root = tmp_path / "root"
    root.mkdir()
    np.savez(root / "t.npz", track=np.zeros((40, 4, 2), np.float32))  # an .npz names each event's array by its id
    m = _csv_with(tmp_path, track="t.npz")
    params = tiny_params()
    params["data"]["root"] = str(root)
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    assert cli_main(["decode", "--params", str(tmp_path / "params.yaml"), "--manifest", str(m),
                     "--out", str(tmp_path / "s.h5")]) == 2
    err = capsys.readouterr().err
    assert "t.npz: the archive holds no array named 'e1'" in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("fields,said", [
    ({"kind": "during"}, "field 'kind': unknown kind 'during'; valid: onset, concurrent"),
    ({"kind": "concurrent", "split": "train", "first_frame": "35", "last_frame": ""},
     "field 'last_frame': missing value (a concurrent event names its last target frame)"),
    ({"kind": "concurrent", "split": "train", "last_frame": "36"},
     "field 'first_frame': a concurrent event's target frames start at the onset or later"),
    ({"kind": "concurrent", "split": "test", "first_frame": "35", "last_frame": "36"},
     "field 'split': a concurrent event is training data; split 'test' would score it"),
])
def test_bad_concurrent_rows_are_named(tmp_path, fields, said):
    m = _csv_with(tmp_path, **fields)
    with pytest.raises(ManifestError) as info:
        load_manifest(m)
    assert str(info.value).startswith(f"{m}: row 2: {said}")


def test_a_concurrent_row_reads_back_and_the_split_params_keep_it_in_train(tmp_path):
    m = _csv_with(tmp_path, kind="concurrent", split="", first_frame="35", last_frame="37")
    (e,) = load_manifest(m, keep_splits=True)
    assert (e.kind, e.first_frame, e.last_frame, e.onset_frame) == ("concurrent", 35, 37, 35)
    # assigned to a held-out split by case, it is dropped: no held-out case contributes one
    got = load_manifest(m, split_fractions={"train": 0.0, "val": 0.0, "test": 1.0})
    assert got == []
