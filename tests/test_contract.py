"""The AffordTissue annotation contract (data/importers/contract.py) and the import stage
(pipeline/ingest.py): a fixture dataset in the contract, every bad field one line, counted skips,
atomic imports, and causality of the decoded samples of every source."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from contract_data import (
    AUTHORS,
    default_clips,
    read_index,
    write_contract,
    write_index,
)

from affordtissue.config import Params, apply_overrides, load_params
from affordtissue.data.importers.contract import (
    ContractError,
    import_contract,
    ordered_polygon,
)
from affordtissue.data.manifest import labelled_frames, load_manifest, load_track
from affordtissue.data.targets import polygon_centroid, polygon_mask
from affordtissue.pipeline.ingest import import_source

REPO = Path(__file__).resolve().parents[1]
IMPORTER = load_params(REPO / "params.yaml").importer


def read(index, root, concurrent=False, **settings):
    import dataclasses

    cfg = dataclasses.replace(IMPORTER.affordtissue, **settings)
    return import_contract(index, root, cfg, IMPORTER.tool_names(), IMPORTER.action_names(), concurrent)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("contract")
    return write_contract(root), root


@pytest.fixture
def copy(dataset, tmp_path):
    """A copy of the fixture dataset a test may damage: (index, root)."""
    _, root = dataset
    dst = tmp_path / "data"
    shutil.copytree(root, dst)
    return dst / "index.csv", dst


def test_the_fixture_dataset_imports_every_clip(dataset):
    index, root = dataset
    got = read(index, root)
    clips = {f"{c.case}_{c.stem}": c for c in default_clips()}
    assert sorted(e.event_id for e in got.events) == sorted(clips)
    assert {e.source for e in got.events} == {"cholec80", "heichole"}
    assert {(e.tool, e.action) for e in got.events} == {("hook", "dissect"), ("grasper", "grasp"),
                                                        ("clipper", "clip"), ("scissors", "cut")}
    for e in got.events:
        c = clips[e.event_id]
        assert e.split == c.split and e.fps == c.fps and (e.height, e.width) == c.size
        # the video is the clip under the data root, re-rooted from the authors' path
        assert Path(e.video).is_relative_to(root.resolve()) and Path(e.video).exists()
        assert Path(e.video).is_dir() == c.frames
        # clip-relative frames: [affordance.start, min(affordance.end, action.start - 1)], onset at the action
        assert (e.first_frame, e.last_frame, e.onset_frame) == (c.aff[0], min(c.aff[1], c.act - 1), c.act)
        track = got.tracks[e.event_id]
        assert track.shape == (c.n, 4, 2) and got.tips[e.event_id].shape == (c.n, 2)
        labelled = np.flatnonzero(labelled_frames(track)).tolist()
        assert labelled == ([c.aff[1] - 3] if c.one_frame else list(range(c.aff[0], c.aff[1] + 1)))
        assert e.annot_frame == labelled[-1]
        assert np.isfinite(got.tips[e.event_id]).all()
    assert got.summary["events"] == 8 and got.summary["skipped"] == {}


def test_contact_points_become_a_polygon_ordered_by_angle_that_keeps_its_centroid():
    square = np.array([[10, 10], [30, 10], [30, 30], [10, 30]], float)
    shuffled = square[[2, 0, 3, 1]]
    poly = ordered_polygon(shuffled)
    assert polygon_mask(poly, 40, 40).sum() == polygon_mask(square, 40, 40).sum() > 300  # simple, not a bow tie
    tri = np.array([[10, 10], [40, 12], [20, 35]], float)
    four = ordered_polygon(tri)
    assert four.shape == (4, 2)
    np.testing.assert_allclose(polygon_centroid(four), tri.mean(axis=0), atol=1e-9)
    def area(p):
        x, y = p[:, 0], p[:, 1]
        return abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2

    assert area(four) == pytest.approx(area(tri))  # the same polygon: the added vertex lies on an edge
    assert abs(int(polygon_mask(four, 50, 50).sum()) - int(polygon_mask(tri, 50, 50).sum())) <= 8  # edge pixels
    np.testing.assert_allclose(polygon_centroid(ordered_polygon(tri[:2])), tri[:2].mean(axis=0))
    np.testing.assert_allclose(ordered_polygon(tri[:1]), np.repeat(tri[:1], 4, axis=0))


def _edit_json(root: Path, case: str, stem: str, edit) -> Path:
    path = root / "raw" / case / "annotation" / f"clip_{stem}.json"
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    return path


def _edit_row(index: Path, k: int, **values) -> None:
    rows = read_index(index)
    rows[k].update(values)
    write_index(index, rows)


FIRST = ("cholec80_1", "1000_1029")


def _pop(key):
    return lambda d: d.pop(key)


BAD_JSON = [
    (_pop("tool"), "field 'tool' missing"),
    (lambda d: d["affordance_range"].pop("end"), "field affordance_range.end missing"),
    (lambda d: d["points"].append({"frameIndex": 1005, "type": "contact", "x": 500.0, "y": 10.0}),
     "field points[144]: point (500, 10) lies outside the 128x96 frame"),
    (lambda d: d["affordance_range"].update(end=1002), "field affordance_range.end: 1002 is before its start 1004"),
    (lambda d: d["action_range"].update(start=1001), "field action_range.start: 1001 is before affordance_range.start 1004"),
    (lambda d: d["points"].append({"frameIndex": 1100, "type": "tool_tip", "x": 1.0, "y": 1.0}),
     "field points[144].frameIndex: frame 1100 is outside the clip [1000, 1029]"),
    (lambda d: d["affordance_range"].update(start=990), "field affordance_range.start: frame 990 is outside the clip"),
    (lambda d: d["points"].append({"frameIndex": 1005, "type": "elbow", "x": 1.0, "y": 1.0}),
     "field points[144].type: 'elbow' is none of"),
    (lambda d: d["points"].append({"frameIndex": 1005, "type": "contact", "x": 1.0, "y": 1.0}),
     "field points: frame 1005 has 5 contact points; the contract has at most 4"),
    (lambda d: d["points"][0].pop("y"), "field points[0].y: missing"),
    (lambda d: d.update(tool="bipolar"), "fields tool/action: 'bipolar'/'  Dissecting ' is not one of the six pairs"),
]


@pytest.mark.parametrize("edit,message", BAD_JSON, ids=[m.split(":")[0][:40] for _, m in BAD_JSON])
def test_every_bad_clip_field_is_one_line_naming_file_clip_and_field(copy, edit, message):
    index, root = copy
    path = _edit_json(root, *FIRST, edit)
    with pytest.raises(ContractError) as e:
        read(index, root)
    text = str(e.value)
    assert "\n" not in text and message in text, text
    assert text.startswith(f"{path.resolve()} (clip cholec80_1/1000_1029)"), text


BAD_ROWS = [
    ({"mp4_path": f"{AUTHORS}/raw/cholec80_1/clips/nope.mp4"}, "row 2 (clip cholec80_1/1000_1029) field mp4_path: "),
    ({"json_path": "../../outside.json"}, "field json_path: ../../outside.json resolves to"),
    ({"clip_num_frames": "31"}, "field clip_num_frames: 31 frames, but start_frame 1000 .. end_frame 1029 holds 30"),
    ({"end_frame": "990"}, "field end_frame: clip frames [1000, 990]"),
    ({"video_fps": "0"}, "field video_fps: must be positive"),
    ({"start_frame": "abc"}, "field start_frame: not a number: 'abc'"),
    ({"split_name": "holdout"}, "field split_name: unknown split 'holdout'"),
    ({"split_name": "test"}, "case 'cholec80_1' is in split 'test' here and in 'train' on row 2"),
    ({"clip_stem": "1000_1029", "case_dir": "cholec80_1"}, "duplicate clip (first on row 2)"),
]


@pytest.mark.parametrize("values,message", BAD_ROWS, ids=[m[:40] for _, m in BAD_ROWS])
def test_every_bad_index_field_is_one_line_naming_the_row(copy, values, message):
    index, root = copy
    k = 1 if "split_name" in values and values["split_name"] == "test" else 0
    if "clip_stem" in values:
        k = 1  # the second row becomes a copy of the first clip
    _edit_row(index, k, **values)
    with pytest.raises(ContractError) as e:
        read(index, root)
    text = str(e.value)
    assert "\n" not in text and message in text and text.startswith(str(index)), text


def test_a_missing_column_and_a_missing_frame_file_are_named(copy):
    index, root = copy
    (root / "images" / "heichole_1_0500_0529" / "frame_00007.png").unlink()
    with pytest.raises(ContractError, match=r"row 4 \(clip heichole_1/0500_0529\) field frames_dir: .*"
                                            r"frame_00007.png missing \(1 of clip_num_frames 30 missing\)"):
        read(index, root)
    rows = read_index(index)
    for r in rows:
        r.pop("video_fps")
    write_index(index, rows)
    with pytest.raises(ContractError, match="column 'video_fps' missing"):
        read(index, root)


def test_unknown_pairs_and_clips_without_targets_are_errors_or_counted_skips(copy):
    index, root = copy
    _edit_json(root, *FIRST, lambda d: d.update(tool="Bipolar", action="coagulate"))
    _edit_json(root, "cholec80_2", "1000_1029", lambda d: d.update(points=[p for p in d["points"] if p["type"] != "contact"]))
    got = read(index, root, on_unknown_pair="skip", on_no_target="skip")
    assert got.summary["skipped"] == {"unknown_pair:bipolar/coagulate": 1, "no_contact_in_target_range": 1}
    assert len(got.events) == 6
    with pytest.raises(ContractError, match=r"clip cholec80_2/1000_1029\): field points: no contact point in the "
                                            r"target frames \[1004, 1024\]"):
        read(index, root, on_unknown_pair="skip")


def test_split_conflicts_can_be_resplit_by_case(copy):
    index, root = copy
    _edit_row(index, 1, split_name="test")
    got = read(index, root, splits="by_case")
    assert {e.split for e in got.events} == {""}  # the import stage's split params assign them by case


def test_an_explicit_reroot_prefix_and_relative_paths(copy):
    index, root = copy
    rows = read_index(index)
    for r in rows:
        for col in ("json_path", "mp4_path", "frames_dir"):
            if r[col]:
                r[col] = r[col].replace(AUTHORS + "/", "")  # relative: taken from the data root
    rows[0]["mp4_path"] = f"/other/prefix/raw/cholec80_1/clips/clip_1000_1029.mp4"
    write_index(index, rows)
    with pytest.raises(ContractError, match=r"row 2 .* field mp4_path: /other/prefix/\S+ -> \S+: not found"):
        read(index, root)  # auto: the one absolute path's folder is the prefix
    assert len(read(index, root, reroot="/other/prefix").events) == 8
    with pytest.raises(ContractError, match=r"row 2 .* field mp4_path: /other/prefix/\S+ does not start with the "
                                            r"re-root prefix '/mnt'"):
        read(index, root, reroot="/mnt")


def _stage_params(root: Path, index: Path, **over) -> Params:
    params = load_params(REPO / "params.yaml")
    return Params(apply_overrides(params, {"data.source": "affordtissue", "data.input": str(index),
                                           "data.root": str(root), **over}))


def test_a_failed_import_leaves_the_previous_one_whole(copy, tmp_path):
    index, root = copy
    out = tmp_path / "imported"
    events, summary = import_source(_stage_params(root, index), out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert set(before) == {"manifest.csv", "tracks.npz", "tips.npz", "summary.json"}
    assert summary["events_per_split"] == {"train": 4, "val": 2, "test": 2}
    _edit_json(root, "heichole_3", "0700_0729", lambda d: d.update(action="suturing"))
    with pytest.raises(ContractError, match="'suturing'"):
        import_source(_stage_params(root, index), out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".imported.tmp-")]
    # what was written reads back: tracks and tips from the npz archives beside the manifest
    again = load_manifest(out / "manifest.csv", root=root, own_files=True)
    assert [e.event_id for e in again] == [e.event_id for e in events]
    one = next(e for e in again if e.event_id == "heichole_1_0500_0529")
    assert labelled_frames(load_track(one)).sum() == 1 and one.last_frame == 24


def assert_causal(samples: Path, events) -> set:
    """Every decoded sample's context frames and target frame lie before its event's action start
    (a concurrent event's: from its onset on, and only in the train split), the target in the
    event's target range and annotated; returns the event ids seen."""
    by_id = {e.event_id: e for e in events}
    with h5py.File(samples, "r") as f:
        ids = [s.decode() for s in f["index/event_id"][:]]
        splits = [s.decode() for s in f["index/split"][:]]
        t0, onset, ctx = f["index/t0"][:], f["index/onset"][:], f["frame_indices"][:]
    for eid, split, t, o, c in zip(ids, splits, t0, onset, ctx):
        e = by_id[eid]
        if e.kind == "concurrent":
            assert split == "train" and c.max() <= t and o == e.onset_frame <= t, eid
        else:  # no context or target frame at or after the action
            assert c.max() <= t < o == e.onset_frame, eid
        assert e.first_frame <= t <= e.last_frame, eid
        track = load_track(e)
        assert track is None or labelled_frames(track)[t], eid
    return set(ids)


def test_decoded_synthetic_samples_are_causal(tiny_run):
    assert assert_causal(tiny_run.samples, tiny_run.events) == {e.event_id for e in tiny_run.events}


def test_synthetic_concurrent_events_are_the_action_frames_of_train_events(tiny_run):
    """importer.concurrent (on in params.yaml): each train clip with its polygon in view after the
    onset gives `<id>-c`, target frames from the onset on, the same track; no held-out case has one."""
    by_id = {e.event_id: e for e in tiny_run.events}
    conc = [e for e in tiny_run.events if e.kind == "concurrent"]
    assert conc and all(e.split == "train" for e in conc)
    held_out = {e.case_id for e in tiny_run.events if e.split != "train"}
    assert not {e.case_id for e in conc} & held_out
    for e in conc:
        base = by_id[e.event_id.removesuffix("-c")]
        assert e.onset_frame == base.onset_frame <= e.first_frame <= e.last_frame
        assert (e.tool, e.action, e.case_id, e.video) == (base.tool, base.action, base.case_id, base.video)
        track = load_track(e)
        np.testing.assert_array_equal(track, load_track(base))
        assert labelled_frames(track)[e.first_frame] and labelled_frames(track)[e.last_frame]


DEV = REPO.parent / "shared" / "realdata" / "cholect50-dev"


@pytest.mark.skipif(not (DEV / "labels" / "VID70.json").exists(),
                    reason="CholecT50 development videos not present (../shared/realdata/cholect50-dev)")
def test_decoded_cholect50_samples_are_causal(tmp_path):
    from affordtissue.pipeline.decode import decode_manifest

    params = Params(apply_overrides(load_params(REPO / "params.yaml"), {
        "data.source": "cholect50", "data.input": str(DEV / "labels" / "VID70.json"), "data.root": str(DEV / "videos"),
        "decode.missing_frames": "hold", "sampling.min_pre_action": 3, "sampling.on_short": "skip",
        "clip.frames": 4, "clip.stride": 1, "clip.px": [32, 32]}))
    events, _ = import_source(params, tmp_path / "imported")
    decode_manifest(tmp_path / "imported" / "manifest.csv", tmp_path / "s.h5", params, root=DEV / "videos",
                    own_files=True)
    assert len(assert_causal(tmp_path / "s.h5", events)) >= 5


def test_decoded_samples_of_the_contract_are_causal_and_only_annotated_frames(copy, tmp_path):
    from affordtissue.pipeline.decode import decode_manifest

    index, root = copy
    params = _stage_params(root, index, **{"sampling.min_pre_action": 1, "clip.frames": 4, "clip.stride": 3,
                                           "clip.px": [32, 32]})
    events, _ = import_source(params, tmp_path / "imported")
    samples = tmp_path / "samples.h5"
    decode_manifest(tmp_path / "imported" / "manifest.csv", samples, params, root=root, own_files=True)
    assert assert_causal(samples, events) == {e.event_id for e in events}
    with h5py.File(samples, "r") as f:
        ids = [s.decode() for s in f["index/event_id"][:]]
        one = {int(t) for eid, t in zip(ids, f["index/t0"][:]) if eid == "heichole_1_0500_0529"}
    assert one == {21}  # annotated on that frame only
