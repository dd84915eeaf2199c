"""Issue 43, "Nothing stale, nothing half-written": one section per numbered case (case 5, the
CholecT50 importer, is tests/test_cholect50.py's).

1. a params file changed while a stage ran: train / evaluate / ablate refuse to write; evaluate
   compares the checkpoint's record with params.yaml; the DVC race (`dvc exp run -S` refused
   while `dvc repro train` runs) leaves no dvc.lock entry for the wrong params.
2. the vision weights' file is part of the stores' identity (a state-dict file, the wheel's .pth),
   and of the DVC embed stages' (data/weights, a dependency; a weights file elsewhere refused).
3. the decoded samples' fingerprint covers the frames' bytes: re-decoded pixels rebuild a store.
4. .dvcignore holds the store builds' working names: a killed embed changes no dependency.
6. a checkpoint with a non-finite weight is refused at load.
7. params checked whole before any work (sizes, token grid, devices, ranges, names, duplicates).
8. names that become paths or shell words match [A-Za-z0-9_-]+.
9. one line, not a traceback: a full disk, non-finite encoder weights, predict --fps inf/nan,
   the wheel's missing file, a .safetensors copy of the wheel's weights, frames linked from
   outside the root, a non-finite target named by its sample.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import yaml
from conftest import REPO
from test_faults import _evaluate, _params_with, _project, _train

from affordtissue.config import cache_sections

torch.set_num_threads(1)


def _set(path: Path, **dotted) -> None:
    """Edit a params file in place (dotted keys)."""
    p = yaml.safe_load(path.read_text())
    for key, value in dotted.items():
        node = p
        *head, last = key.split(".")
        for k in head:
            node = node[k]
        node[last] = value
    path.write_text(yaml.safe_dump(p))


def _one_line(err: str) -> str:
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err


# ---- 1. params changed while a stage ran ----


def test_1_check_unchanged_names_each_changed_key(tmp_path):
    from affordtissue.config import ParamsChanged, check_unchanged, load_params

    path = _params_with(tmp_path, lambda p: None)
    params = load_params(path)
    check_unchanged(params)  # nothing changed
    _set(path, **{"train.epochs": 3, "decoder": "cross_attn"})
    with pytest.raises(ParamsChanged, match=r"decoder: was 'adaln', now 'cross_attn'; train.epochs: was 12, now 3"):
        check_unchanged(params)
    with pytest.raises(ParamsChanged, match="train.epochs: was 12, now 3"):
        check_unchanged(params, quick=True)  # the edit changed the file's mtime and size


def test_1_the_quick_check_reads_the_file_only_when_its_stat_changed(tmp_path):
    import os

    from affordtissue.config import ParamsChanged, check_unchanged, load_params

    path = _params_with(tmp_path, lambda p: None)
    params = load_params(path)
    st = path.stat()
    text = path.read_text()
    assert "epochs: 12" in text
    path.write_text(text.replace("epochs: 12", "epochs: 13", 1))  # same size, same inode
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    check_unchanged(params, quick=True)  # the stat is as loaded: not read
    with pytest.raises(ParamsChanged, match="train.epochs: was 12, now 13"):
        check_unchanged(params)  # the full check reads it


def test_1_train_whose_params_change_while_it_runs_writes_nothing(tiny_run, tmp_path, capsys, monkeypatch):
    from affordtissue.pipeline import train as tr

    params, stores = _project(tiny_run, tmp_path)
    ckpt = tmp_path / "model.safetensors"
    real = tr.train_decoder

    def edited_meanwhile(*args, **kwargs):  # a `dvc exp run -S train.epochs=3` while training runs
        out = real(*args, **kwargs)
        _set(params, **{"train.epochs": 3})
        return out

    monkeypatch.setattr(tr, "train_decoder", edited_meanwhile)
    assert _train(params, stores, tiny_run, ckpt) == 2
    err = _one_line(capsys.readouterr().err)
    assert "changed while this run ran (train.epochs: was 8, now 3)" in err and not ckpt.exists()


def test_1_evaluate_whose_params_change_while_it_runs_writes_nothing(tiny_run, tmp_path, capsys, monkeypatch):
    from affordtissue.pipeline import evaluate as ev

    params, stores = _project(tiny_run, tmp_path)
    real = ev.figure_rows

    def edited_meanwhile(*args, **kwargs):
        out = real(*args, **kwargs)
        _set(params, **{"eval.threshold": 0.3})
        return out

    monkeypatch.setattr(ev, "figure_rows", edited_meanwhile)
    metrics = tmp_path / "m" / "full.json"
    assert _evaluate(params, stores, tiny_run, tiny_run.checkpoint, metrics) == 2
    err = _one_line(capsys.readouterr().err)
    assert "eval.threshold: was 0.5, now 0.3" in err
    assert not metrics.parent.exists() or not any(metrics.parent.iterdir())


def test_1_ablate_whose_params_change_while_it_runs_writes_nothing(tmp_path, monkeypatch, capsys):
    from affordtissue.cli import main
    from affordtissue.pipeline import ablate

    params = _params_with(tmp_path, lambda p: None)
    monkeypatch.setattr(ablate, "run_seeds", lambda *a, **k: (_set(params, **{"ablations.seeds": [0, 1]}),
                                                               {"0": {"overall": {"pck@0.1": 1.0}, "run": {"overrides": {}}}})[1])
    out = tmp_path / "a.json"
    assert main(["ablate", "--params", str(params), "--variant", "full", "--out", str(out),
                 "--runs-out", str(tmp_path / "r.json")]) == 2
    assert "ablations.seeds: was [0, 1, 2], now [0, 1]" in _one_line(capsys.readouterr().err)
    assert not out.exists()


def test_1_report_whose_params_change_while_it_runs_writes_nothing(tmp_path, monkeypatch):
    from affordtissue.config import ParamsChanged
    from affordtissue.evaluation import report
    from affordtissue.pipeline import report as report_stage

    params = _params_with(tmp_path, lambda p: None)
    (tmp_path / "metrics").mkdir()
    (tmp_path / "metrics" / "full.json").write_text("{}")
    monkeypatch.setattr(report, "results_md", lambda *a: (_set(params, **{"ablations.seeds": [0]}), "results")[1])
    monkeypatch.setattr(report, "ablations_md", lambda *a: "ablations")
    args = SimpleNamespace(params=str(params), metrics=str(tmp_path / "metrics"), figures=str(tmp_path / "f"),
                           results=str(tmp_path / "results.md"), ablations=str(tmp_path / "ablations.md"),
                           chart=str(tmp_path / "chart.csv"), frames=str(tmp_path / "metrics" / "full_frames.csv"))
    with pytest.raises(ParamsChanged, match=r"ablations.seeds: was \[0, 1, 2\], now \[0\]"):
        report_stage.write_reports(args)
    assert not (tmp_path / "results.md").exists() and not (tmp_path / "ablations.md").exists()


def test_1_evaluate_refuses_a_checkpoint_trained_with_other_train_params(tiny_run, tmp_path, capsys):
    params, stores = _project(tiny_run, tmp_path, **{"train.epochs": 3, "model.depth": 2})
    metrics = tmp_path / "m" / "full.json"
    assert _evaluate(params, stores, tiny_run, tiny_run.checkpoint, metrics) == 2
    err = capsys.readouterr().err
    assert "train.epochs: checkpoint 8, params 3" in err and "model.depth: checkpoint 1, params 2" in err
    assert not metrics.exists()


def _dvc_env() -> dict:
    return dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}", OMP_NUM_THREADS="1",
                AFFORDTISSUE_THREADS="1", PYTHONPATH=str(REPO / "src"))


@pytest.mark.slow
def test_1_a_refused_dvc_exp_run_during_repro_train_records_no_wrong_params(tiny_run, tmp_path):
    """The issue's race, with the train stage alone over the tiny run's caches: `dvc exp run -S
    train.epochs=3` fails (the repro holds DVC's lock) but rewrites params.yaml; train then stops
    at that epoch's end (not after its 400 epochs) naming the key, and dvc.lock records nothing."""
    from conftest import tiny_params
    from test_pipeline import dvc, make_project

    from affordtissue.config import apply_overrides

    params = apply_overrides(tiny_params(), {"vision_encoder.batch_size": 16, "train.epochs": 400})
    proj = make_project(tmp_path, params)
    pipeline = yaml.safe_load((proj / "dvc.yaml").read_text())
    pipeline["stages"] = {"train": pipeline["stages"]["train"]}
    (proj / "dvc.yaml").write_text(yaml.safe_dump(pipeline, sort_keys=False))
    (proj / "data/decoded").mkdir(parents=True)
    shutil.copy(tiny_run.samples, proj / "data/decoded/samples.h5")
    shutil.copytree(tiny_run.text_store, proj / "data/embeddings/text/minilm.zarr")
    shutil.copytree(tiny_run.video_store, proj / "data/embeddings/video_swin3d_t_clip.zarr")
    subprocess.run(["git", "add", "-A"], cwd=proj, check=True, timeout=60)
    subprocess.run(["git", "commit", "-qm", "train only"], cwd=proj, check=True, timeout=60)
    env = _dvc_env()
    repro = subprocess.Popen([dvc(), "repro", "train"], cwd=proj, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 300
        while not list((proj / "dvclive").glob(".train.tmp-*")):  # training has started
            assert repro.poll() is None, repro.stdout.read()
            assert time.monotonic() < deadline, "train did not start"
            time.sleep(0.2)
        refused = subprocess.run([dvc(), "exp", "run", "-S", "train.epochs=3"], cwd=proj, env=env,
                                 capture_output=True, text=True, timeout=300)
        assert refused.returncode != 0, refused.stdout + refused.stderr
        changed = yaml.safe_load((proj / "params.yaml").read_text())["train"]["epochs"]
        if changed == 400:  # a DVC that refuses before it writes: the same edit, by hand
            _set(proj / "params.yaml", **{"train.epochs": 3})
        out, _ = repro.communicate(timeout=600)
    finally:
        if repro.poll() is None:
            repro.kill()
    # "changed while this run ran": the edit came while train ran, and train stopped there
    assert repro.returncode != 0 and "train.epochs: was 400, now 3" in out, out[-3000:]
    assert "changed while this run ran" in out and "epoch 400/400" not in out, out[-3000:]
    lock = proj / "dvc.lock"
    assert not lock.exists() or "train" not in (yaml.safe_load(lock.read_text()) or {}).get("stages", {})
    assert not (proj / "models/full/model.safetensors").exists()


# ---- 2. the weights file in the stores' identity ----


def _lite_weights(tmp_path: Path, perturb: float = 0.0) -> Path:
    from affordtissue.encoders.weights import wheel_weights_path

    sd = torch.load(wheel_weights_path("efficientnet_lite0"), map_location="cpu", weights_only=True)
    if perturb:
        sd["_conv_stem.weight"] = sd["_conv_stem.weight"] + perturb
    path = tmp_path / "w" / "lite0.pth"
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(sd, path)
    return path


def test_2_a_changed_weights_file_makes_the_store_stale(tiny_run, tmp_path, capsys):
    from test_embed import write_decoded

    from affordtissue.cli import main
    from affordtissue.config import load_params
    from affordtissue.data.cache import load_cache
    from affordtissue.data.stores import read_attrs
    from affordtissue.encoders.weights import file_sha256

    weights = _lite_weights(tmp_path)
    over = {"vision_encoder.name": "efficientnet_lite0",
            "vision_encoder.weights.efficientnet_lite0": str(weights)}
    params, stores = _project(tiny_run, tmp_path, **over)
    samples = write_decoded(tmp_path / "samples.h5")  # 6 samples at the tiny clip settings
    store = stores / "video_efficientnet_lite0_clip.zarr"
    argv = ["embed-video", "--params", str(params), "--samples", str(samples), "--out", str(store)]
    assert main(argv) == 0
    load_cache(samples, stores, **cache_sections(load_params(params)))  # current: accepted
    before = read_attrs(store)["weights_sha256"]
    torch.save(torch.load(_lite_weights(tmp_path / "other", perturb=0.01), weights_only=True), weights)
    ckpt = tmp_path / "model.safetensors"
    assert main(["train", "--params", str(params), "--samples", str(samples), "--stores", str(stores),
                 "--out", str(ckpt), "--live", ""]) == 2
    err = capsys.readouterr().err
    assert f"video store {store}" in err and f"weights_sha256: stored {before!r}" in err and not ckpt.exists()
    assert main(argv) == 0  # the embed stage rebuilds it for the new file
    assert read_attrs(store)["weights_sha256"] == file_sha256(weights) != before
    load_cache(samples, stores, **cache_sections(load_params(params)))


def test_2_the_embed_stages_refuse_a_weights_file_outside_their_weights_folder(tiny_run, tmp_path, capsys):
    from test_embed import write_decoded

    from affordtissue.cli import main

    weights = _lite_weights(tmp_path)  # tmp_path/w/lite0.pth
    wdir = tmp_path / "data" / "weights"
    wdir.mkdir(parents=True)
    params, stores = _project(tiny_run, tmp_path, **{"vision_encoder.name": "efficientnet_lite0",
                                                     "vision_encoder.weights.efficientnet_lite0": str(weights)})
    samples = write_decoded(tmp_path / "samples.h5")
    store = stores / "video_efficientnet_lite0_clip.zarr"
    argv = ["embed-video", "--params", str(params), "--samples", str(samples), "--out", str(store),
            "--weights-dir", str(wdir)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"vision_encoder.weights.efficientnet_lite0 = {str(weights)!r} lies outside {wdir}" in err
    assert not store.exists()


def test_2_require_tracked_takes_names_and_paths_under_the_folder(tmp_path):
    from affordtissue.pipeline.embed import require_tracked

    wdir = tmp_path / "data" / "weights"
    (wdir / "hf-folder").mkdir(parents=True)
    (wdir / "a.pth").write_bytes(b"x")
    (tmp_path / "b.pth").write_bytes(b"y")
    for ok in ("none", "imagenet", "hub@main", "KINETICS400_V1", str(wdir / "a.pth"), str(wdir / "hf-folder"),
               str(wdir / "missing.pth")):  # a missing file is the loader's error, naming it
        require_tracked(ok, "p", wdir)
    for bad in (str(tmp_path / "b.pth"), str(wdir / ".." / ".." / "b.pth"), str(tmp_path)):
        with pytest.raises(ValueError, match=r"p = .* lies outside .*weights, the folder the DVC embed stages depend on"):
            require_tracked(bad, "p", wdir)


def test_2_a_changed_weights_file_makes_dvc_list_the_embed_stages(tmp_path, monkeypatch):
    """The repository's own embed stages, recorded by `dvc commit` over placeholder inputs: a
    weights file under data/weights rewritten afterwards makes `dvc status` list both."""
    from dvc.repo import Repo

    pipeline = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    for name in ("embed_text", "embed_video"):
        stage = pipeline[name].get("do", pipeline[name])
        assert "data/weights" in stage["deps"] and "--weights-dir data/weights" in " ".join(stage["cmd"].split())
    root = tmp_path / "repo"
    for name in ("dvc.yaml", "params.yaml", "stages", "src", "data/weights"):
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (shutil.copytree if (REPO / name).is_dir() else shutil.copy)(REPO / name, root / name)
    weights = root / "data" / "weights" / "lite0.pth"
    weights.write_bytes(b"weights one")
    _set(root / "params.yaml", **{"vision_encoder.weights.efficientnet_lite0": "data/weights/lite0.pth"})
    key = f"{yaml.safe_load((root / 'params.yaml').read_text())['vision_encoder']['name']}_clip"
    for placeholder in ("data/decoded/samples.h5", f"data/embeddings/video_{key}.zarr/zarr.json",
                        "data/embeddings/text/minilm.zarr/zarr.json"):
        (root / placeholder).parent.mkdir(parents=True, exist_ok=True)
        (root / placeholder).write_text("{}")
    monkeypatch.chdir(root)
    repo = Repo.init(str(root), no_scm=True)
    targets = ["embed_text", f"embed_video@{key}"]
    try:
        repo.config["core"]["analytics"] = False
        for t in targets:
            repo.commit(t, force=True)
        repo._reset()
        assert repo.status(targets) == {}
        weights.write_bytes(b"weights two")  # same name, other bytes
        repo._reset()
        changed = repo.status(targets)
        assert changed == {t: [{"changed deps": {"data/weights": "modified"}}] for t in targets}, changed
    finally:
        repo.close()


def test_2_and_9_the_wheel_file_is_checked_by_its_name_and_a_missing_one_is_named(tmp_path, monkeypatch):
    from affordtissue.encoders import frame
    from affordtissue.encoders.weights import EncoderWeightsMissing

    real = frame.wheel_weights_path("efficientnet_lite0")
    copy = tmp_path / real.name
    sd = torch.load(real, map_location="cpu", weights_only=True)
    sd["_fc.bias"] = sd["_fc.bias"] + 1.0
    torch.save(sd, copy)
    monkeypatch.setattr(frame, "wheel_weights_path", lambda name: copy)
    with pytest.raises(ValueError, match=rf"{copy.name}: sha256 .* does not start with 57934424, the hash in its name"):
        frame.build_lite("efficientnet_lite0", "imagenet", 0)
    copy.unlink()
    with pytest.raises(EncoderWeightsMissing, match=r"imagenet weights: .* is missing: reinstall it"):
        frame.build_lite("efficientnet_lite0", "imagenet", 0)


def test_9_a_safetensors_copy_of_the_wheel_weights_loads_by_key_names(tmp_path):
    from safetensors.torch import save_file

    from affordtissue.encoders import frame
    from affordtissue.encoders.common import state_sha256

    sd = torch.load(frame.wheel_weights_path("efficientnet_lite0"), map_location="cpu", weights_only=True)
    path = tmp_path / "lite0.safetensors"
    save_file({k: v.contiguous() for k, v in sd.items()}, str(path))  # stored sorted by name
    net, _, _ = frame.build_lite("efficientnet_lite0", str(path), 0)
    ref, _, _ = frame.build_lite("efficientnet_lite0", "imagenet", 0)
    assert state_sha256(net) == state_sha256(ref)


# ---- 3. the samples' fingerprint covers the frames' bytes ----


def test_3_re_decoded_pixels_change_the_fingerprint_and_rebuild_the_store(tiny_run, tmp_path):
    import cv2
    import h5py
    from conftest import import_synthetic, tiny_params

    from affordtissue.data.stores import read_attrs
    from affordtissue.pipeline import embed
    from affordtissue.pipeline.decode import decode_manifest

    synth = tmp_path / "synthetic"
    shutil.copytree(tiny_run.synth_dir, synth)
    params = tiny_params()
    first, second = tmp_path / "a.h5", tmp_path / "b.h5"
    manifest = import_synthetic(synth, tmp_path / "imported", params)
    decode_manifest(manifest, first, params, root=synth, own_files=True)
    for video in sorted((synth / "videos").glob("*.mp4")):  # same names, frame counts, fps, size
        cap = cv2.VideoCapture(str(video))
        fps, frames = cap.get(cv2.CAP_PROP_FPS), []
        while (ok := cap.read())[0]:
            frames.append(ok[1])
        cap.release()
        h, w = frames[0].shape[:2]
        out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        for f in frames:
            out.write(cv2.convertScaleAbs(f, alpha=0.7, beta=40))
        out.release()
    decode_manifest(manifest, second, params, root=synth, own_files=True)
    with h5py.File(first) as a, h5py.File(second) as b:
        assert json.loads(a.attrs["params"]) == json.loads(b.attrs["params"])
        assert a.attrs["frames_sha256"] != b.attrs["frames_sha256"]
        assert a.attrs["fingerprint"] != b.attrs["fingerprint"]
        new_fingerprint = b.attrs["fingerprint"]
    store = tmp_path / "video_pixels_clip.zarr"
    pixels = dict(name="pixels", weights="none", stages=[0, 1], seed=0, context="clip", batch_size=16, amp="none",
                  clip_cfg=tiny_run.configs["clip"])
    embed.embed_video_store(first, store, **pixels)
    embed.embed_video_store(second, store, **pixels)
    assert read_attrs(store)["fingerprint"] == new_fingerprint


# ---- 4. .dvcignore: the store builds' working names are not data ----


def test_4_a_killed_embeds_leftovers_change_no_data_embeddings_dependency(tmp_path, monkeypatch):
    from dvc.repo import Repo

    root = tmp_path / "repo"
    emb = root / "data" / "embeddings"
    (emb / "video_a.zarr").mkdir(parents=True)
    (emb / "video_a.zarr" / "zarr.json").write_text("{}")
    (emb / "text" / "minilm.zarr").mkdir(parents=True)
    (emb / "text" / "minilm.zarr" / "zarr.json").write_text("{}")
    shutil.copy(REPO / ".dvcignore", root / ".dvcignore")
    monkeypatch.chdir(root)
    repo = Repo.init(str(root), no_scm=True)
    try:
        repo.config["core"]["analytics"] = False
        repo.stage.add(name="ablate", cmd="true", deps=["data/embeddings"])
        repo.reproduce("ablate")
        assert repo.status() == {}
        # what a killed `embed-video` / `embed-text` leaves beside the stores
        (emb / "video_a.zarr.lock").write_text('{"pid": 1}')
        (emb / "video_b.zarr.partial" / "stage2").mkdir(parents=True)
        (emb / "video_b.zarr.partial" / "zarr.json").write_text("{}")
        (emb / "video_b.zarr.partial.blocks").mkdir()
        (emb / "video_b.zarr.partial.blocks" / "block-0.json").write_text("{}")
        (emb / "text" / ".minilm.zarr.tmp-1a2b3c4d.zarr").mkdir()
        (emb / "text" / ".minilm.zarr.tmp-1a2b3c4d.zarr" / "zarr.json").write_text("{}")
        repo._reset()
        assert repo.status() == {}
        (emb / "video_a.zarr" / "zarr.json").write_text('{"changed": 1}')  # a real change still shows
        repo._reset()
        assert "ablate" in repo.status()
    finally:
        repo.close()


# ---- 6. non-finite checkpoints refused at load ----


def test_6_predict_on_a_checkpoint_with_a_nan_weight_is_one_line(tiny_run, tmp_path, capsys):
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from affordtissue.cli import main

    with safe_open(str(tiny_run.checkpoint), framework="pt") as f:
        metadata = f.metadata()
    state = load_file(str(tiny_run.checkpoint))
    name = sorted(k for k, v in state.items() if v.is_floating_point())[0]
    state[name] = state[name].clone()
    state[name].view(-1)[0] = float("nan")
    bad = tmp_path / "nan.safetensors"
    save_file(state, str(bad), metadata=metadata)
    ev = tiny_run.events[0]
    out = tmp_path / "out"
    assert main(["predict", "--checkpoint", str(bad), "--video", ev.video, "--tool", ev.tool, "--action", ev.action,
                 "--frames", "5", "--overlay", "none", "--out", str(out)]) == 2
    err = _one_line(capsys.readouterr().err)
    assert f"{bad}: weights are not finite: {name} has 1 NaN/inf values" in err and not out.exists()


# ---- 7. params checked whole, before any work ----


@pytest.mark.parametrize("edit,message", [
    (lambda p: p["clip"].update(px=[112.0, 112]), "clip.px = [112.0, 112]: expected 2 whole numbers"),
    (lambda p: p["clip"].update(px=["112", 112]), "clip.px = ['112', 112]: expected 2 whole numbers"),
    (lambda p: p["targets"].update(px=[56.5, 56]), "targets.px = [56.5, 56]: expected 2 whole numbers"),
    (lambda p: p["clip"].update(px=[36, 36]), "targets.px = [56, 56]: the decoder outputs [24, 24] "
                                              "(efficientnet_lite0 stages [2, 3] at clip.px [36, 36]"),
    (lambda p: p["model"].update(patch=4), "targets.px = [56, 56]: the decoder outputs [28, 28]"),
    (lambda p: p["model"].update(tokens="fine"), "a 14x14 fine token grid"),
    (lambda p: p["vision_encoder"]["stages"].update(efficientnet_lite0=["x"]),
     "vision_encoder.stages.efficientnet_lite0 = ['x']: 'x' is not a stage of efficientnet_lite0"),
    (lambda p: p["vision_encoder"]["stages"].update(swin3d_t=[]), "vision_encoder.stages.swin3d_t = []: expected a non-empty"),
    (lambda p: p["vision_encoder"]["stages"].update(swin3d_t=[3, 2]), "stages are listed finest first"),
    (lambda p: p["vision_encoder"].update(weights={}), "vision_encoder.weights = {}: no entry for"),
    (lambda p: p.update(device="cuda:99"), "device = 'cuda:99': this machine has"),
    (lambda p: p["data"].update(root=""), "data.root = '': expected a non-empty path"),
    (lambda p: p["augment"].update(scale=[1.2, 0.8]), "augment.scale = [1.2, 0.8]: a range [low, high]"),
    (lambda p: p["train"].update(lr=1e39), "train.lr = 1e+39: must be <= 3.4"),
    (lambda p: p["split"].update(fractions={"train": 0, "val": 0, "test": 0}), "the fractions are all 0"),
    (lambda p: p["text_encoder"].update(template="{surgery: the {tool} will"), "text_encoder.template = "),
    (lambda p: p["text_encoder"].update(template="the {tool} will {verb}"), "field {verb}; allowed"),
    (lambda p: p["ablations"]["variants"].update(vision_swin3d_t={"vision_encoder.name": "swin3d_t", "model.patch": 4}),
     "ablations.variants.vision_swin3d_t: targets.px = [56, 56]: the decoder outputs [28, 28]"),
])
def test_7_params_that_can_never_work_are_refused_at_load(tmp_path, capsys, edit, message):
    from affordtissue.cli import main

    params = _params_with(tmp_path, edit)
    assert main(["baselines", "--params", str(params), "--samples", str(tmp_path / "none.h5"),
                 "--out", str(tmp_path / "b.json")]) == 2
    err = _one_line(capsys.readouterr().err)
    assert err.startswith("affordtissue baselines: error: ") and message in err, err


def test_7_duplicate_yaml_keys_are_refused_as_dvc_refuses_them(tmp_path, capsys):
    from affordtissue.cli import main

    path = _params_with(tmp_path, lambda p: None)
    text = path.read_text()
    path.write_text(text.replace("train:\n", "train:\n  epochs: 120\n", 1))
    assert main(["baselines", "--params", str(path), "--samples", "x.h5", "--out", str(tmp_path / "b.json")]) == 2
    err = _one_line(capsys.readouterr().err)
    assert "not valid YAML" in err and "duplicate key 'epochs'" in err


def test_7_every_checked_in_params_file_and_preset_passes_the_whole_check():
    from affordtissue.config import apply_overrides, load_params, thaw, validate

    base = thaw(load_params(REPO / "params.yaml"))
    for preset in sorted((REPO / "presets").glob("*.yaml")):
        validate(apply_overrides(base, yaml.safe_load(preset.read_text()), validate_result=False))


# ---- 8. names that become paths or shell words ----


@pytest.mark.parametrize("edit,message", [
    (lambda p: p["ablations"]["variants"].update({"x;touch INJECTED;": {}}),
     "ablations.variants: name 'x;touch INJECTED;' must match [A-Za-z0-9_-]+"),
    (lambda p: p["ablations"]["variants"].update({"a b": {}}), "ablations.variants: name 'a b' must match"),
    (lambda p: p["ablations"]["variants"].update({"../up": {}}), "ablations.variants: name '../up' must match"),
])
def test_8_a_variant_name_that_is_not_a_plain_word_is_refused_by_load_params(tmp_path, edit, message):
    from affordtissue.config import ConfigError, load_params

    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]").replace("+", r"\+")):
        load_params(_params_with(tmp_path, edit))
    assert not (tmp_path / "INJECTED").exists()


# ---- 9. one line, not a traceback ----


def _full_disk(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def test_9_a_full_disk_in_decode_names_the_file_and_keeps_the_previous_store(tiny_run, tmp_path, capsys, monkeypatch):
    from conftest import tiny_params

    from affordtissue.cli import main
    from affordtissue.pipeline import decode

    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({**tiny_params(), "data": {**tiny_params()["data"], "root": str(tiny_run.synth_dir)}}))
    out = tmp_path / "samples.h5"
    out.write_bytes(b"the previous store")
    monkeypatch.setattr(decode.FrameWriter, "add", _full_disk)
    assert main(["decode", "--params", str(params), "--manifest", str(tiny_run.manifest), "--out", str(out)]) == 2
    err = _one_line(capsys.readouterr().err)
    assert f"{out}: writing it failed (No space left on device); the previous samples.h5 is kept" in err
    assert out.read_bytes() == b"the previous store" and sorted(p.name for p in tmp_path.iterdir()) == [
        "params.yaml", "samples.h5"]


def test_9_a_full_disk_in_train_names_the_file_and_keeps_the_previous_checkpoint(tiny_run, tmp_path, capsys,
                                                                                monkeypatch):
    params, stores = _project(tiny_run, tmp_path, **{"train.epochs": 1})
    ckpt = tmp_path / "model.safetensors"
    ckpt.write_bytes(b"the previous checkpoint")
    monkeypatch.setattr(Path, "write_bytes", _full_disk)
    assert _train(params, stores, tiny_run, ckpt) == 2
    err = _one_line(capsys.readouterr().err)
    assert f"{ckpt}: writing it failed (No space left on device)" in err
    monkeypatch.undo()
    assert ckpt.read_bytes() == b"the previous checkpoint" and not list(tmp_path.glob(".model.safetensors.tmp-*"))


def test_9_a_full_disk_in_evaluate_names_the_file_and_keeps_the_previous_metrics(tiny_run, tmp_path, capsys,
                                                                                 monkeypatch):
    params, stores = _project(tiny_run, tmp_path)
    metrics = tmp_path / "m" / "full.json"
    metrics.parent.mkdir()
    metrics.write_text("{}")
    monkeypatch.setattr(np, "savez_compressed", _full_disk)
    assert _evaluate(params, stores, tiny_run, tiny_run.checkpoint, metrics) == 2
    err = _one_line(capsys.readouterr().err)
    assert f"{metrics.parent / 'pred.npz'}: writing it failed (No space left on device)" in err
    assert metrics.read_text() == "{}" and not list(metrics.parent.glob(".pred.npz.tmp-*"))


def test_9_non_finite_encoder_weights_are_one_line_and_leave_no_partial_store(tiny_run, tmp_path, capsys):
    from affordtissue.cli import main

    weights = _lite_weights(tmp_path, perturb=float("nan"))
    params, stores = _project(tiny_run, tmp_path, **{"vision_encoder.weights.efficientnet_lite0": str(weights)})
    out = stores / "video_efficientnet_lite0_clip.zarr"
    assert main(["embed-video", "--params", str(params), "--samples", str(tiny_run.samples),
                 "--encoder", "efficientnet_lite0", "--context", "clip", "--out", str(out)]) == 2
    err = _one_line(capsys.readouterr().err)
    assert f"{weights}: weights are not finite: _conv_stem.weight has" in err
    assert not out.exists() and not Path(f"{out}.partial").exists()


@pytest.mark.parametrize("fps", ["inf", "nan", "0", "-5"])
def test_9_predict_fps_that_is_no_frame_rate_is_refused(tiny_run, tmp_path, capsys, fps):
    from affordtissue.cli import main

    ev = tiny_run.events[0]
    with pytest.raises(SystemExit) as stop:
        main(["predict", "--checkpoint", str(tiny_run.checkpoint), "--video", ev.video, "--tool", ev.tool,
              "--action", ev.action, "--fps", fps, "--seconds", "1", "--out", str(tmp_path / "out")])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert f"argument --fps: '{fps}': a frame rate is a finite number > 0" in err and "Traceback" not in err


def test_9_frames_linked_from_outside_the_root_are_refused(tmp_path):
    from affordtissue.pipeline.decode import DecodeError, check_frames_inside

    root, outside = tmp_path / "root", tmp_path / "elsewhere"
    folder = root / "videos" / "VID01"
    folder.mkdir(parents=True)
    outside.mkdir()
    (outside / "000001.png").write_bytes(b"png")
    (folder / "000000.png").write_bytes(b"png")
    (folder / "000002.png").symlink_to(folder / "000000.png")  # a link inside the root is fine
    check_frames_inside([SimpleNamespace(video=str(folder))], root, "data.root")
    (folder / "000001.png").symlink_to(outside / "000001.png")
    with pytest.raises(DecodeError, match=rf"000001.png: a link to {outside / '000001.png'}, outside data.root"):
        check_frames_inside([SimpleNamespace(video=str(folder))], root, "data.root")


def test_9_a_non_finite_target_names_its_sample():
    from affordtissue.evaluation.metrics import score_frames

    with pytest.raises(ValueError, match=r"sample VID01-e0-t12: target has 100 non-finite values of 100"):
        score_frames(np.zeros((1, 10, 10), np.float32), None, np.array([[5.0, 5.0]]), np.array([np.nan]),
                     np.array([[10, 10]]), names=["VID01-e0-t12"])
