"""`affordtissue lovo` end to end on a few frames of the three CholecT50 development videos.

The fixture cuts each video's label file and frame folder to its first frames (a handful of
events per video), so the whole leave-one-video-out command (import, one decode and embed of
every video, three folds of two seeds of training, scoring, the priors, the report) runs in
seconds on the tiny clip and decoder.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from conftest import REPO

from affordtissue.cli import main as cli_main
from affordtissue.data.samples import load_index

DEV = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "cholect50-dev"  # beside the checkout
needs_dev = pytest.mark.skipif(not (DEV / "labels" / "VID68.json").exists(),
                               reason="CholecT50 development videos not present (../shared/realdata/cholect50-dev)")

# Last label frame kept per video: 3-5 events each (grasper-grasp; VID73 also hook-dissect).
CUT = {"VID68": 75, "VID70": 190, "VID73": 300}
TINY = ["clip.px=[32,32]", "clip.frames=4", "targets.px=[16,16]", "model.dim=32", "model.depth=1",
        "model.heads=2", "model.text_hidden=32", "train.epochs=2", "train.batch_size=8",
        "vision_encoder.amp=bf16", "device=cpu", "vision_encoder.stages.efficientnet_lite0=[2,3]", "lovo.recipes={}",
        "importer.concurrent=true"]


def _few_frames(dst: Path) -> tuple[Path, Path]:
    """(labels, videos) of the dev videos cut to their first frames (copied: a frame linked from
    outside data.root is refused)."""
    labels, videos = dst / "labels", dst / "videos"
    labels.mkdir(parents=True)
    for vid, last in CUT.items():
        doc = json.loads((DEV / "labels" / f"{vid}.json").read_text())
        doc["annotations"] = {k: v for k, v in doc["annotations"].items() if int(k) <= last}
        (labels / f"{vid}.json").write_text(json.dumps(doc))
        (videos / vid).mkdir(parents=True)
        for png in sorted((DEV / "videos" / vid).glob("*.png")):
            if int(png.stem) <= last:
                shutil.copy(png, videos / vid / png.name)
    return labels, videos


def _lovo(labels, videos, work, out, *extra) -> int:
    args = ["lovo", "--labels", str(labels), "--frames-root", str(videos), "--params", str(REPO / "params.yaml"),
            "--preset", "cholect50", "--seeds", "0", "1", "--work", str(work), "--out", str(out)]
    for s in TINY:
        args += ["-S", s]
    return cli_main(args + list(extra))  # a test's own -S after TINY's


@pytest.mark.slow
@needs_dev
def test_lovo_command_end_to_end_holds_each_video_out(tmp_path, monkeypatch):
    from affordtissue.evaluation.metrics import concurrent_rows
    from affordtissue.pipeline import decode, embed, lovo

    calls = {"decode": 0, "embed_video": 0}

    def counted(name, fn):
        def wrapper(*args, **kwargs):
            calls[name] += 1
            return fn(*args, **kwargs)
        return wrapper

    monkeypatch.setattr(decode, "decode_manifest", counted("decode", decode.decode_manifest))
    monkeypatch.setattr(embed, "embed_video_store", counted("embed_video", embed.embed_video_store))
    labels, videos = _few_frames(tmp_path / "data")
    assert _lovo(labels, videos, tmp_path / "work", tmp_path / "out") == 0
    assert calls == {"decode": 1, "embed_video": 1}  # every video decoded and embedded once for three folds

    doc = json.loads((tmp_path / "out" / "lovo.json").read_text())
    assert doc["videos"] == sorted(CUT) and doc["seeds"] == [0, 1]
    assert doc["config"]["vision_encoder"] == "efficientnet_lite0" and doc["config"]["text_encoder"] == "minilm"
    assert set(doc["config"]["loss"]) == {"bce", "soft_iou", "spatial_ce"}
    metrics = {"pck@0.1", "pck@0.05", "assd", "hd", "dice"}
    n_test = 0
    roles = load_index(tmp_path / "work" / "samples.h5", _targets())
    for vid, fold in doc["folds"].items():
        assert fold["test_video"] == [vid] and fold["train_videos"] == sorted(set(CUT) - {vid})
        assert fold["samples"]["val"] == 0 and fold["samples"]["test"] > 0
        model = fold["model"]
        assert sorted(model["seeds"]) == ["0", "1"]
        assert metrics <= set(model["mean"]) and metrics <= set(model["std"])
        n = model["seeds"]["0"]["overall"]["n"]
        assert fold["pair_prior"]["overall"]["n"] == fold["centre_prior"]["overall"]["n"] == n
        n_test += n
        # The held-out video never appears among the fold's training rows (views included), and
        # a fold's rows are those a decode of its own train/test manifest gives.
        case, split = lovo.own_cases(roles), lovo.fold_splits(roles, vid)
        assert vid not in set(case[split == "train"]) and set(case[split == "test"]) == {vid}
        assert set(case[split == "train"]) == set(CUT) - {vid}
        role = roles.columns["split"]
        assert (role[split == "train"] == "train").all() and (role[split == "test"] == "test").all()
        assert fold["samples"] == {"train": int((split == "train").sum()), "val": 0, "test": int((split == "test").sum())}
        assert not any("#test" in r["sample_id"] for r in json.loads(
            (tmp_path / "work" / vid / "fold.json").read_text())["records"]["model"]["0"])
        # concurrent samples (importer.concurrent in params.yaml) train, never test; the tool-now prior scores
        assert fold["concurrent_samples"] > 0 and "tool_now" in fold and fold["tool_now_fallback"] <= n
        assert not concurrent_rows(roles)[split == "test"].any()
    pooled = doc["pooled"]
    assert pooled["model"]["seeds"]["1"]["overall"]["n"] == pooled["pair_prior"]["overall"]["n"] == n_test
    iv = pooled["intervals"]["model"]["pck@0.1"]
    assert iv["frames"] == n_test and iv["lo"] <= iv["mean"] <= iv["hi"]
    assert set(pooled["paired"]) == {"pair_prior", "centre_prior", "tool_now"}
    assert metrics <= set(pooled["model"]["mean"])
    md = (tmp_path / "out" / "lovo.md").read_text()
    assert "## Pooled" in md and all(f"Held out {v}" in md for v in CUT) and "pair prior" in md

    # Kept folds decode and embed nothing.
    assert _lovo(labels, videos, tmp_path / "work", tmp_path / "out3") == 0
    assert calls == {"decode": 1, "embed_video": 1}
    assert json.loads((tmp_path / "out3" / "lovo.json").read_text()) == doc

    # Deterministic: one fold again, into new folders, gives the same numbers.
    assert _lovo(labels, videos, tmp_path / "work2", tmp_path / "out2", "--videos", "VID70") == 0
    again = json.loads((tmp_path / "out2" / "lovo.json").read_text())
    assert again["folds"]["VID70"] == doc["folds"]["VID70"]


@pytest.mark.slow
@needs_dev
def test_nested_selection_never_sees_the_held_out_video(tmp_path):
    """Two recipes: the outer fold VID70 runs both, and picks one by inner folds on VID68 and
    VID73 alone (each held out in turn); the model rows are the chosen recipe's."""
    labels, videos = _few_frames(tmp_path / "data")
    recipes = "lovo.recipes={pre_onset: {importer.concurrent: false}, concurrent: {importer.concurrent: true}}"
    assert _lovo(labels, videos, tmp_path / "work", tmp_path / "out", "--videos", "VID70", "-S", recipes) == 0
    doc = json.loads((tmp_path / "out" / "lovo.json").read_text())
    sel = doc["selection"]["folds"]["VID70"]
    assert set(sel["inner"]) == {"pre_onset", "concurrent"} and sel["chosen"] in sel["inner"]
    best = max(sel["inner"].values())
    assert sel["inner"][sel["chosen"]] == best and doc["folds"]["VID70"]["recipe"] == sel["chosen"]
    assert doc["folds"]["VID70"]["model"] == doc["recipes"][sel["chosen"]]["folds"]["VID70"]["model"]
    for w, other in (("VID68", "VID73"), ("VID73", "VID68")):
        for r in sel["inner"]:
            inner = json.loads((tmp_path / "work" / "VID70" / f"inner-{w}-{r}.json").read_text())["doc"]
            assert inner["test_video"] == [w] and inner["train_videos"] == [other]
            assert (inner["concurrent_samples"] > 0) == (r == "concurrent")
    assert doc["recipes"]["pre_onset"]["folds"]["VID70"]["model"] != doc["recipes"]["concurrent"]["folds"]["VID70"]["model"]
    md = (tmp_path / "out" / "lovo.md").read_text()
    assert "## Nested selection" in md and "## Every recipe on the outer folds" in md


def _targets():
    from affordtissue.config import apply_overrides, load_params, section

    return section(apply_overrides(load_params(REPO / "params.yaml"), {"targets.px": [16, 16]}), "targets")


@needs_dev
def test_lovo_refuses_a_validation_metric_and_an_unknown_video(tmp_path):
    labels, videos = _few_frames(tmp_path / "data")
    with pytest.raises(SystemExit):  # argparse: --seeds needs a value
        cli_main(["lovo", "--labels", str(labels), "--frames-root", str(videos), "--seeds"])
    rc = _lovo(labels, videos, tmp_path / "w", tmp_path / "o", "-S", "train.select_metric=pck@0.1")
    assert rc == 2 and not (tmp_path / "o").exists()
    rc = _lovo(labels, videos, tmp_path / "w", tmp_path / "o", "--videos", "VID99")
    assert rc == 2 and not (tmp_path / "o").exists()


def test_a_fold_reruns_after_an_edit_to_any_module_it_runs_or_new_frames(tmp_path, monkeypatch):
    """The fold cache's key covers the fold's whole import closure (as tests/test_dvc_deps.py walks
    it) and its frames: a kept fold.json can never hold results of other code or other frames
    (once, a fold made under an inverted region mask outlived the fix)."""
    from test_dvc_deps import PKG, closure, module_file

    from affordtissue.pipeline import lovo

    manifest = tmp_path / "manifest.csv"
    manifest.write_text("x\n")
    frames = tmp_path / "VID01"
    frames.mkdir()
    (frames / "000001.png").write_bytes(b"a")
    params, seeds = {"a": 1}, [0]
    key = lovo.fold_key(params, seeds, manifest, [frames])
    assert lovo.fold_key(params, seeds, manifest, [frames]) == key
    ran = closure({module_file("affordtissue.pipeline.lovo")})
    assert {PKG / "data" / "regions.py", PKG / "data" / "sampling.py", PKG / "data" / "cache.py",
            PKG / "data" / "stores.py", PKG / "config.py", PKG / "encoders" / "video.py"} <= ran
    real = type(manifest).read_bytes
    for edited in sorted(ran):
        monkeypatch.setattr(type(manifest), "read_bytes",
                            lambda p, e=edited: real(p) + (b"# edited" if p == e else b""))
        assert lovo.fold_key(params, seeds, manifest, [frames]) != key, edited.relative_to(PKG)
    monkeypatch.setattr(type(manifest), "read_bytes", real)
    (frames / "000002.png").write_bytes(b"b")
    assert lovo.fold_key(params, seeds, manifest, [frames]) != key


def test_lovo_reads_the_affordtissue_contract_with_the_import_stages_params(tmp_path):
    """Any source the import stage reads: the contract fixture (tests/contract_data.py), its
    cases as the held-out videos, tracks and tips carried into the roles manifest."""
    from contract_data import write_contract

    index = write_contract(tmp_path / "contract")
    args = ["lovo", "--input", str(index), "--root", str(tmp_path / "contract"), "--params", str(REPO / "params.yaml"),
            "--preset", "", "-S", "data.source=affordtissue", "-S", "sampling.min_pre_action=1",
            "-S", "clip.stride=2", "--seeds", "0", "--videos", "heichole_1", "--work", str(tmp_path / "work"),
            "--out", str(tmp_path / "out")]
    for s in TINY:
        args += ["-S", s]
    assert cli_main(args) == 0
    doc = json.loads((tmp_path / "out" / "lovo.json").read_text())
    assert doc["source"] == "affordtissue" and doc["videos"] == ["heichole_1"]
    fold = doc["folds"]["heichole_1"]
    assert fold["test_video"] == ["heichole_1"] and "heichole_1" not in fold["train_videos"]
    assert fold["samples"]["test"] == 1  # the one clip of that case, annotated on one frame
    assert (tmp_path / "work" / "import" / "tracks.npz").exists()


def test_tool_now_prior_is_the_last_labelled_context_frame_else_the_pair_prior():
    """Known answers: row 0's hook is labelled on context frames 3 and 5 -> a Gaussian at frame
    5's tip; row 1's grasper is never labelled in its context -> its pair's prior map."""
    from types import SimpleNamespace

    import numpy as np

    from affordtissue.evaluation.baselines import centre_prior
    from affordtissue.pipeline import lovo

    index = SimpleNamespace(
        columns={"case_id": np.array(["V1#test", "V1#test"]), "tool": np.array(["hook", "grasper"]),
                 "pair": np.array([0, 3])},
        frame_indices=np.array([[2, 3, 4, 5], [2, 3, 4, 5]]))
    positions = {"V1": {"hook": {3: (0.1, 0.1), 5: (0.78125, 0.3125), 9: (0.5, 0.5)}, "grasper": {8: (0.2, 0.2)}}}
    pair_maps = np.random.default_rng(0).random((6, 8, 16)).astype(np.float32)
    maps, fallback = lovo.tool_now_maps(index, np.array([0, 1]), positions, pair_maps, (0.1, 0.1), (8, 16))
    assert fallback == 1
    np.testing.assert_array_equal(maps[0], centre_prior(8, 16, (0.1, 0.1), at=(0.78125, 0.3125)))
    assert np.unravel_index(maps[0].argmax(), maps[0].shape) == (2, 12)   # the pixels whose centres are (12.5, 2.5)
    np.testing.assert_array_equal(maps[1], pair_maps[3])
    # a sparse folder: frames 4 and 5 are not on disk and show frame 3, where the grasper is not
    # labelled, nor the hook's last label (5) is shown: the hook's Gaussian sits at frame 3's tip
    maps, fallback = lovo.tool_now_maps(index, np.array([0, 1]), positions, pair_maps, (0.1, 0.1), (8, 16),
                                        on_disk={"V1": [1, 2, 3, 8, 9]})
    assert fallback == 1
    np.testing.assert_array_equal(maps[0], centre_prior(8, 16, (0.1, 0.1), at=(0.1, 0.1)))
