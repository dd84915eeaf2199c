"""The synthetic benchmark (`affordtissue synthesize`): determinism, contracts, atomic writes."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from conftest import cfg_of, repo_params

from affordtissue.constants import PAIRS
from affordtissue.data.importers.contract import import_contract
from affordtissue.pipeline import synthesize as cli
from affordtissue.synth import anatomy, dataset
from affordtissue.synth.dataset import assign_pairs, pair_counts, synthesize, timing

# Six events (one per pair at floor 1/6), 18 frames each at 96x64: a dataset in about a second.
TINY = dict(seed=0, cases=2, events_per_case=3, width=96, height=64, fps=10, pre_action_s=1.0,
            lead_in_s=0.6, post_action_s=0.2, pair_floor=0.16, occlusion_rate=0.5,
            smokeout_rate=0.5, splits={"train": 0.6, "val": 0.2, "test": 0.2})


def contract(folder):
    """The contract in `folder` read by the import stage's reader: (events, tracks, tips)."""
    from affordtissue.config import load_params

    imp = load_params(Path(__file__).resolve().parents[1] / "params.yaml").importer
    got = import_contract(Path(folder) / "index.csv", folder, imp.affordtissue, imp.tool_names(), imp.action_names(),
                         concurrent=False)
    return got.events, got.tracks, got.tips


def frames(video: str) -> np.ndarray:
    cap = cv2.VideoCapture(video)
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        out.append(f)
    cap.release()
    return np.stack(out)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The tiny dataset, made through the CLI entry point (params file -> folder + contact sheet)."""
    root = tmp_path_factory.mktemp("synth")
    params = root / "params.yaml"
    full = repo_params()
    full["synth"].update(TINY)
    params.write_text(yaml.safe_dump(full))
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args(["--params", str(params), "--out", str(root / "data")])
    assert cli.run(args) == 0
    return root


def test_cli_outputs(built):
    data = built / "data"
    assert (data / "index.csv").is_file() and (data / "tools.npz").is_file()
    assert len(list((data / "clips").glob("*.json"))) == len(list((data / "videos").glob("*.mp4"))) == 6
    assert not [p for p in built.iterdir() if p.name.startswith(".data.")]  # no temp folder left


def test_contract_imports_and_matches_config(built):
    events, tracks, tips = contract(built / "data")
    cfg = cfg_of("synth", **TINY)
    n, first, onset = timing(cfg)
    assert len(events) == cfg.cases * cfg.events_per_case
    assert {(e.action, e.tool) for e in events} == set(PAIRS)
    for e in events:
        assert e.source == "synthetic" and e.split in ("train", "val", "test")
        # the contract's target frames: every frame of [first, onset), the annotated one the last
        assert (e.first_frame, e.last_frame, e.onset_frame, e.annot_frame) == (first, onset - 1, onset, onset - 1)
        assert (e.width, e.height, e.fps) == (96, 64, 10.0)
        assert tracks[e.event_id].shape == (n, 4, 2) and tips[e.event_id].shape == (n, 2)
    # split is a function of the case
    by_case = {}
    for e in events:
        assert by_case.setdefault(e.case_id, e.split) == e.split


def test_videos_decode_to_manifest_frame_count_and_fps(built):
    events, _, _ = contract(built / "data")
    n, _, _ = timing(cfg_of("synth", **TINY))
    for e in events:
        cap = cv2.VideoCapture(e.video)
        assert cap.isOpened()
        assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(e.fps)
        cap.release()
        f = frames(e.video)
        assert f.shape == (n, e.height, e.width, 3)
        rgb = f[..., ::-1].reshape(-1, 3).astype(float).mean(axis=0)
        assert rgb[0] > rgb[2]  # liver, fat, blood: a red-yellow scene, so the channels are RGB -> BGR


def test_target_polygon_inside_frame_at_every_pre_action_frame(built):
    events, tracks, _ = contract(built / "data")
    for e in events:
        track = tracks[e.event_id]
        n, _, _ = timing(cfg_of("synth", **TINY))
        assert track.dtype == np.float32 and track.shape == (n, 4, 2)
        np.testing.assert_array_equal(track[e.annot_frame], np.asarray(e.keypoints, np.float32))
        assert np.isnan(track[:e.first_frame]).all()
        post = track[e.onset_frame + 1:]  # the action's frames: annotated where the polygon is in view
        seen = ~np.isnan(post).any(axis=(1, 2))
        assert (post[seen] >= 0).all() and (post[seen][..., 0] <= e.width).all() and (post[seen][..., 1] <= e.height).all()
        pre = track[e.first_frame:e.onset_frame + 1]
        assert (pre[..., 0] >= 0).all() and (pre[..., 0] <= e.width).all()
        assert (pre[..., 1] >= 0).all() and (pre[..., 1] <= e.height).all()
        # and inside the scope circle of radius >= 0.49 * width
        c = np.array([e.width / 2, e.height / 2])
        assert (np.linalg.norm(pre - c, axis=-1) <= 0.49 * e.width).all()


def test_acting_tool_reaches_target_at_onset_and_starts_far(built):
    events, tracks, tip_tracks = contract(built / "data")
    meta = json.loads((built / "data" / "synth_meta.json").read_text())["events"]
    tips = np.load(built / "data" / "tools.npz")
    for e in events:
        roles = [t["role"] for t in meta[e.event_id]["tools"]]
        acting = tips[e.event_id][roles.index("acting")]
        # the contract's tool_tip points are the acting tool's tip wherever it is in view
        seen = np.isfinite(tip_tracks[e.event_id]).all(axis=1)
        assert seen[e.onset_frame]
        np.testing.assert_array_equal(tip_tracks[e.event_id][seen], acting[seen])
        centroid = tracks[e.event_id][e.onset_frame].mean(axis=0)
        assert np.linalg.norm(acting[e.onset_frame] - centroid) < 1.0
        # kinds in the scene: the acting type once, others distinct from it
        kinds = [t["kind"] for t in meta[e.event_id]["tools"]]
        assert kinds.count(e.tool) == 1 and 1 <= len(kinds) <= 3
    # (that it starts far away is checked on the default timing, in the camera test: this tiny
    # config's 1 s pre-action range is shorter than the longest final approach, 2 s)


def test_occluded_events_hide_the_target_late_not_early(built):
    meta = json.loads((built / "data" / "synth_meta.json").read_text())["events"]
    occl = {k: m for k, m in meta.items() if m["occluder"]}
    assert len(occl) == round(TINY["occlusion_rate"] * len(meta))
    for m in occl.values():
        start, onset = m["occluded_frames"]
        assert TINY["lead_in_s"] * TINY["fps"] < start < onset
        assert min(m["occluded_fraction"]) > 0.5


def test_smokeouts_hide_the_whole_view_then_clear(built, tmp_path):
    meta = json.loads((built / "data" / "synth_meta.json").read_text())["events"]
    assert sum(bool(m["smokeout_frames"]) for m in meta.values()) == round(TINY["smokeout_rate"] * len(meta))
    # longer clips than TINY's, so that there are clear frames on both sides of the smoke
    cfg = cfg_of("synth", **{**TINY, "cases": 1, "pre_action_s": 2.4, "lead_in_s": 1.2, "smokeout_rate": 1.0,
                         "occlusion_rate": 0.0, "pair_floor": 0.0, "splits": {"train": 1.0}})
    synthesize(cfg, tmp_path / "smoky")
    events, _, _ = contract(tmp_path / "smoky")
    meta = json.loads((tmp_path / "smoky" / "synth_meta.json").read_text())["events"]
    for e in events:
        a, b = meta[e.event_id]["smokeout_frames"]
        assert 0 < a <= b < e.onset_frame
        v = frames(e.video).astype(np.float32)
        # the scene's structure in the middle of the scope: a band-pass (sensor noise and the
        # scope's light falloff filtered out)
        h, w = v.shape[1:3]
        detail = [(cv2.GaussianBlur(f, (0, 0), 1.5) - cv2.GaussianBlur(f, (0, 0), 6.0))[h // 4: 3 * h // 4, w // 4: 3 * w // 4].std()
                  for f in v]
        clear = [t for t in range(len(v)) if t < a - 3 or t > b + 5]
        assert clear, e.event_id
        assert max(detail[a: b + 1]) < 0.2 * np.median([detail[t] for t in clear]), e.event_id


def test_same_seed_gives_identical_dataset(built, tmp_path):
    synthesize(cfg_of("synth", **TINY), tmp_path / "again")
    a, b = built / "data", tmp_path / "again"
    assert (a / "index.csv").read_bytes() == (b / "index.csv").read_bytes()
    # every file, videos included, is byte-identical (DVC sees an unchanged output)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
    events, _, _ = contract(b)
    for e in events:
        name = Path(e.video).name
        np.testing.assert_array_equal(frames(str(a / "videos" / name)), frames(e.video))


def test_different_seed_gives_different_layout(built, tmp_path):
    g0 = anatomy.make_anatomy(dataset.case_rng(0, 0)).gb.center
    g1 = anatomy.make_anatomy(dataset.case_rng(1, 0)).gb.center
    assert np.abs(g0 - g1).max() > 5.0
    synthesize(cfg_of("synth", **{**TINY, "seed": 1}), tmp_path / "seed1")
    k0 = {e.event_id: e.keypoints for e in contract(built / "data")[0]}
    k1 = {e.event_id: e.keypoints for e in contract(tmp_path / "seed1")[0]}
    assert all(np.abs(np.subtract(k0[i], k1[i])).max() > 1.0 for i in k0)


def test_pair_counts_follow_paper_with_floor():
    counts = pair_counts(144, 0.08)
    assert sum(counts) == 144 and min(counts) >= 12
    assert counts[0] == max(counts) and counts[3] == sorted(counts)[-2]  # hook, then grasper-grasp
    assert pair_counts(6, 1 / 6) == [1] * 6
    with pytest.raises(ValueError, match="pair_floor"):
        pair_counts(10, 0.2)
    with pytest.raises(ValueError, match="cannot give"):
        pair_counts(5, 0.1)


def test_default_assignment_is_deterministic_and_covers_every_split():
    cfg = cfg_of("synth")
    slots, split = assign_pairs(cfg)
    assert slots == assign_pairs(cfg)[0]
    assert all(len(s) == cfg.events_per_case for s in slots)
    flat = [p for s in slots for p in s]
    assert np.bincount(flat, minlength=6).tolist() == pair_counts(len(flat), cfg.pair_floor)
    for name in ("train", "val", "test"):
        pairs = {p for c, s in enumerate(slots) if split[dataset.case_id(c)] == name for p in s}
        assert pairs == set(range(6)), name
    assert assign_pairs(dataclasses.replace(cfg, seed=1))[0] != slots


def test_default_plans_keep_the_target_in_view_and_start_the_acting_tool_far():
    """Plans only (no pixels): many default-size events, every pre-action frame checked."""
    from affordtissue.synth.scene import inside_view, plan_event

    n, first, onset = timing(cfg_of("synth"))
    for case in range(3):
        anat = anatomy.make_anatomy(dataset.case_rng(0, case))
        for pair in range(6):
            for occ in ("", "tool", "flap" if PAIRS[pair][1] != "grasper" else "smoke"):
                plan = plan_event(anat, pair, occ, np.random.default_rng([case, pair, len(occ)]), n, first, onset,
                                  25, 426, 240, smokeout=bool((case + pair) % 2))
                assert inside_view(plan.track[first:onset + 1], 426, 240, plan.camera.radius, 2.0).all()
                # at the first usable frame the acting tool is well away from the target
                assert np.linalg.norm(plan.acting.tip[first] - plan.camera.target_view[first]) > 0.2 * 426


def test_the_view_frames_the_targets_the_prompt_tells_apart():
    """The targets of the pairs that share the event's tool (grasper, scissors) or action (dissect)
    are in view with its own in most frames, so that the view alone tells neither; clip-clipper
    shares neither."""
    from affordtissue.synth.scene import apply, inside_view, plan_event

    n, first, onset = timing(cfg_of("synth"))
    framed = []
    for case in range(4):
        anat = anatomy.make_anatomy(dataset.case_rng(0, case))
        for pair, (action, tool) in enumerate(PAIRS):
            rivals = [q for q, (a, k) in enumerate(PAIRS) if q != pair and (a == action or k == tool)]
            for k in range(2):
                plan = plan_event(anat, pair, "", np.random.default_rng([case, pair, k]), n, first, onset,
                                  25, 426, 240)
                if not rivals:
                    assert plan.rival is None
                    continue
                assert plan.rival.shape == (len(rivals), 2)
                framed.append(inside_view(apply(plan.camera.M, plan.rival)[first:onset + 1], 426, 240,
                                          plan.camera.radius, 0.0).mean())
    assert np.mean(framed) > 0.8, np.mean(framed)


def test_acting_jaws_do_not_tell_the_action_before_the_final_approach():
    from affordtissue.synth.scene import _opening

    n, onset, fps = 100, 80, 25
    for tool, actions in (("grasper", ("grasp", "dissect")), ("scissors", ("cut", "dissect"))):
        a, b = (_opening(tool, act, n, onset, fps, 0.2) for act in actions)
        early = slice(0, onset - int(0.8 * fps))
        assert np.allclose(a[early], 0.2) and np.allclose(b[early], 0.2)
        assert a[onset - 3] > 0.9 and b[onset - 3] < 0.25  # open for grasp/cut just before, tips in for dissect


def test_the_duct_is_clipped_in_every_event_but_the_clippers():
    anat = anatomy.make_anatomy(np.random.default_rng(3))
    rng = np.random.default_rng(0)
    for pair, (_, tool) in enumerate(PAIRS):
        if tool != "clipper":
            assert all(len(anatomy.sample_target(anat, pair, rng).clips) == 3 for _ in range(5))
    assert {len(anatomy.sample_target(anat, PAIRS.index(("clip", "clipper")), rng).clips) for _ in range(20)} == {0, 1}


def test_camera_stands_still_through_a_smokeout():
    from affordtissue.synth.scene import (
        SMOKEOUT_FALL_S,
        SMOKEOUT_PRE_HOLD_S,
        SMOKEOUT_RISE_S,
        plan_event,
    )

    cfg = cfg_of("synth")
    n, first, onset = timing(cfg)
    anat = anatomy.make_anatomy(np.random.default_rng(7))
    plan = plan_event(anat, 0, "", np.random.default_rng(3), n, first, onset, cfg.fps, cfg.width, cfg.height,
                      smokeout=True)
    a, b = plan.smokeout_frames
    assert first - 1.0 * cfg.fps <= a <= b < onset and plan.smokeout[a:b + 1].min() > 0.99
    h0 = int(np.ceil(a - (SMOKEOUT_RISE_S + SMOKEOUT_PRE_HOLD_S) * cfg.fps))
    h1 = int(b + SMOKEOUT_FALL_S * cfg.fps)
    M = plan.camera.M
    assert np.abs(M[h0:h1 + 1] - M[h0]).max() < 0.01     # the view before the smoke is the view under it (px)
    assert np.abs(M[: h0 - 10] - M[h0]).max() > 1e-3     # and the camera moves before (this plan pans)


def test_failed_run_keeps_previous_dataset(built, tmp_path, monkeypatch):
    import shutil

    out = tmp_path / "data"
    shutil.copytree(built / "data", out)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    calls = {"n": 0}
    real = dataset.render_event

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("disk full (simulated)")
        return real(*a, **k)

    monkeypatch.setattr(dataset, "render_event", flaky)
    with pytest.raises(RuntimeError, match="simulated"):
        synthesize(cfg_of("synth", **{**TINY, "seed": 3}), out)
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert [p.name for p in tmp_path.iterdir()] == ["data"]  # the temporary folder is gone


def test_the_camera_holder_keeps_the_view_still_between_moves():
    """Plans only: the view stands still for stretches (the context frames of a target frame then
    show the scene where it is at t0) and moves in between (pan, zoom, roll all go on)."""
    from affordtissue.synth.scene import CAMERA_DWELL_S, plan_event

    cfg = cfg_of("synth")
    n, first, onset = timing(cfg)
    anat = anatomy.make_anatomy(np.random.default_rng(11))
    still, moved = [], []
    for s in range(24):
        plan = plan_event(anat, s % 6, "", np.random.default_rng(s), n, first, onset, cfg.fps, cfg.width,
                          cfg.height, smokeout=bool(s % 2))
        M = plan.camera.M
        step = np.abs(np.diff(M, axis=0)).max(axis=(1, 2))          # per-frame change of the view map
        # no jump: a lead pan that a still view held back is not snapped onto the target at `first`
        assert np.abs(np.diff(plan.camera.target_view, axis=0)).max() < 20.0
        still.append((step < 1e-3).mean())
        moved.append(np.abs(M - M[0]).max())
        # a still stretch at least as long as the shortest dwell, less the eased ends
        d = np.diff(np.r_[0, (step < 1e-3).astype(int), 0])
        longest = (np.flatnonzero(d == -1) - np.flatnonzero(d == 1)).max()
        assert longest >= (CAMERA_DWELL_S[0] - 0.6) * cfg.fps - 1
    assert 0.25 < np.mean(still) < 0.9
    # most views move at some point (the rest wait out a smoke-out between two still views)
    assert np.mean(np.array(moved) > 5.0) >= 0.75
