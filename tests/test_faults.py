"""Faults a run must notice rather than compute on: each section covers one kind of damage."""

from __future__ import annotations

import json
import logging
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import text_args
from test_embed import SWIN, _files, write_decoded

from affordtissue.data.stores import (
    StoreDamaged,
    StoreIncomplete,
    StoreMismatch,
    open_text_store,
    open_video_store,
    partial_path,
    write_text_store,
)
from affordtissue.encoders.video import VideoEncoder
from affordtissue.pipeline import embed

torch.set_num_threads(1)

# ---- damaged stores ----
# A video store of N=6 rows in shards of 4 (blocks: rows 0..3 and 4..5), stages 1 and 2: each
# array has one file per block, `stage{k}/c.<b>.0.0.0` and `written/c.<b>`.

BLOCKS = {0: (0, 3), 1: (4, 5)}


def _block_file(array: str, block: int) -> str:
    return f"{array}/c.{block}" + (".0.0.0" if array.startswith("stage") else "")


def _damage(file: Path, how: str) -> None:
    if how == "delete":
        file.unlink()
    elif how == "truncate":
        data = file.read_bytes()
        file.write_bytes(data[: len(data) // 2])
    elif how == "flip":
        data = bytearray(file.read_bytes())
        i = len(data) // 2
        data[i:i + 4] = bytes(b ^ 0xFF for b in data[i:i + 4])
        file.write_bytes(bytes(data))
    elif how == "garbage":
        file.write_text("{not json")
    else:
        raise ValueError(how)


@pytest.fixture(scope="module")
def fault_samples(tmp_path_factory):
    return write_decoded(tmp_path_factory.mktemp("fault_decoded") / "samples.h5")


@pytest.fixture(scope="module")
def fault_clean(fault_samples, tmp_path_factory):
    out = tmp_path_factory.mktemp("fault_clean") / "video.zarr"
    embed.embed_video_store(fault_samples, out, **SWIN)
    return out


@pytest.fixture
def copy_of(tmp_path):
    def copy(store: Path) -> Path:
        dst = tmp_path / store.name
        shutil.copytree(store, dst)
        return dst
    return copy


@pytest.fixture
def encoder_calls(monkeypatch):
    """The batch sizes the video encoder is called with (the first is embed's shape probe)."""
    real, calls = VideoEncoder.embed, []

    def counting(self, clips, context="clip"):
        calls.append(len(clips))
        return real(self, clips, context)

    monkeypatch.setattr(VideoEncoder, "embed", counting)
    return calls


@pytest.mark.parametrize("how", ["delete", "truncate", "flip"])
@pytest.mark.parametrize("array", ["stage1", "stage2", "written"])
def test_damaged_video_shard_is_refused_naming_store_array_and_rows(fault_clean, copy_of, array, how):
    store = copy_of(fault_clean)
    block = 1 if how != "truncate" else 0
    rel = _block_file(array, block)
    _damage(store / rel, how)
    before = _files(store)
    with pytest.raises(StoreDamaged) as err:
        open_video_store(store)
    msg = str(err.value)
    first, last = BLOCKS[block]
    assert str(store) in msg and rel in msg and f"{array} rows {first}..{last}" in msg, msg
    assert ("is missing" if how == "delete" else "has changed") in msg, msg
    assert "affordtissue embed-video --encoder swin3d_t --context clip" in msg, msg
    assert "rebuilds the damaged blocks only" in msg, msg
    assert isinstance(err.value, StoreMismatch) and isinstance(err.value, ValueError)
    assert [(d.array, d.file, d.start, d.stop) for d in err.value.damage] == [(array, rel, first, last + 1)]
    assert _files(store) == before  # opening never writes


def test_every_damaged_block_is_named_and_unread_stages_are_not_checked(fault_clean, copy_of):
    store = copy_of(fault_clean)
    _damage(store / _block_file("stage2", 0), "delete")
    _damage(store / _block_file("stage2", 1), "flip")
    with pytest.raises(StoreDamaged) as err:
        open_video_store(store)
    assert "stage2 rows 0..3" in str(err.value) and "stage2 rows 4..5" in str(err.value)
    (feats,), _ = open_video_store(store, stages=[1])  # stage1 and written are intact
    np.testing.assert_array_equal(feats, open_video_store(fault_clean, stages=[1])[0][0])


def test_a_file_where_none_was_written_is_damage(tmp_path):
    out = tmp_path / "text.zarr"
    embed.embed_text_store(out, **text_args("none"))  # all-zero embeddings: Zarr stores no chunk file
    assert not (out / "embeddings" / "c.0.0").exists()
    assert open_text_store(out)[0].shape == (18, 1)
    (out / "embeddings" / "c.0.0").write_bytes(b"\x00" * 16)
    with pytest.raises(StoreDamaged, match="none was written"):
        open_text_store(out)


@pytest.mark.parametrize("how", ["delete", "truncate", "flip"])
def test_damaged_text_store_is_refused_naming_the_store(tmp_path, how):
    out = tmp_path / "text.zarr"
    emb = np.random.default_rng(0).standard_normal((18, 8)).astype(np.float32)
    write_text_store(out, emb, {"encoder": "fake"})
    np.testing.assert_array_equal(open_text_store(out)[0], emb)
    _damage(out / "embeddings" / "c.0.0", how)
    with pytest.raises(StoreDamaged) as err:
        open_text_store(out)
    msg = str(err.value)
    assert str(out) in msg and "embeddings rows 0..17" in msg and "embeddings/c.0.0" in msg, msg
    assert "affordtissue embed-text --encoder fake" in msg, msg


@pytest.mark.parametrize("rel", ["zarr.json", "stage1/zarr.json", "written/zarr.json"])
@pytest.mark.parametrize("how", ["delete", "garbage", "flip"])
def test_damaged_video_metadata_is_named_not_a_key_error(fault_clean, copy_of, rel, how):
    store = copy_of(fault_clean)
    _damage(store / rel, how)
    with pytest.raises(StoreDamaged) as err:
        open_video_store(store)
    assert str(store) in str(err.value) and rel in str(err.value), str(err.value)
    if how == "delete":
        assert "is missing" in str(err.value)


@pytest.mark.parametrize("rel", ["zarr.json", "embeddings/zarr.json"])
def test_missing_text_metadata_is_named(tmp_path, rel):
    out = tmp_path / "text.zarr"
    embed.embed_text_store(out, **text_args("none"))
    (out / rel).unlink()
    with pytest.raises(StoreDamaged, match="is missing") as err:
        open_text_store(out)
    assert str(out) in str(err.value) and rel in str(err.value) and "embed-text" in str(err.value)


def test_altered_attributes_are_damage(tmp_path, fault_clean, fault_samples, copy_of):
    out = tmp_path / "text.zarr"
    embed.embed_text_store(out, **text_args("none"))
    meta = json.loads((out / "zarr.json").read_text())
    meta["attributes"]["prompts"][0] = "cut the artery"
    (out / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(StoreDamaged, match=r"zarr.json \(group attributes\) have changed"):
        open_text_store(out)
    store = copy_of(fault_clean)
    meta = json.loads((store / "zarr.json").read_text())
    meta["attributes"]["preprocessing"] = "something else"
    (store / "zarr.json").write_text(json.dumps(meta, indent=2))
    with pytest.raises(StoreDamaged, match="rebuilds the store"):
        open_video_store(store)
    embed.embed_video_store(fault_samples, store, **SWIN)  # rebuilt whole: its attributes are not trusted
    assert _files(store) == _files(fault_clean)


def test_damaged_text_store_is_rebuilt(tmp_path):
    out, ref = tmp_path / "text.zarr", tmp_path / "ref.zarr"
    embed.embed_text_store(ref, **text_args("none"))
    embed.embed_text_store(out, **text_args("none"))
    (out / "zarr.json").unlink()
    with pytest.raises(StoreDamaged, match="zarr.json"):
        open_text_store(out)
    embed.embed_text_store(out, **text_args("none"))
    assert _files(out) == _files(ref)


@pytest.mark.parametrize("damage, calls, rebuilt", [
    ({"stage2/c.1.0.0.0": "delete"}, [1, 2], ["rows 4..5"]),
    ({"stage1/c.0.0.0.0": "truncate"}, [1, 2, 2], ["rows 0..3"]),
    ({"written/c.1": "flip", "stage1/c.0.0.0.0": "flip"}, [1, 2, 2, 2], ["rows 0..3", "rows 4..5"]),
    ({"written/c.0": "delete"}, [1, 2, 2], ["rows 0..3"]),
    ({"stage2/zarr.json": "delete"}, [1], []),         # metadata rewritten, no block rebuilt
    ({"zarr.json": "delete"}, [1, 2, 2, 2], []),       # no checksums left: rebuilt whole
])
def test_embed_repairs_a_damaged_store_to_the_clean_bytes(fault_clean, fault_samples, copy_of, encoder_calls,
                                                          caplog, damage, calls, rebuilt):
    store = copy_of(fault_clean)
    for rel, how in damage.items():
        _damage(store / rel, how)
    with pytest.raises(StoreMismatch):
        open_video_store(store)
    with caplog.at_level(logging.INFO, logger="affordtissue"):
        embed.embed_video_store(fault_samples, store, **SWIN)
    assert encoder_calls == calls
    logged = [r.getMessage() for r in caplog.records if "rebuilding the damaged block" in r.getMessage()]
    assert len(logged) == len(rebuilt) and all(rows in m for rows, m in zip(rebuilt, logged)), logged
    assert all(rel in "\n".join(logged) for rel in damage if not rel.endswith("zarr.json"))
    assert _files(store) == _files(fault_clean)  # every file, byte for byte
    assert not partial_path(store).exists()
    open_video_store(store)


def test_a_verified_store_is_left_alone(fault_clean, fault_samples, copy_of, encoder_calls, caplog):
    store = copy_of(fault_clean)
    before = {p: p.stat().st_mtime_ns for p in store.rglob("*")}
    with caplog.at_level(logging.INFO, logger="affordtissue"):
        embed.embed_video_store(fault_samples, store, **SWIN)
    assert encoder_calls == [1] and "verified; nothing to do" in caplog.text
    assert {p: p.stat().st_mtime_ns for p in store.rglob("*")} == before


def test_a_resumed_build_rebuilds_its_damaged_blocks(fault_clean, fault_samples, tmp_path, monkeypatch):
    out = tmp_path / "video.zarr"
    real, calls = VideoEncoder.embed, []

    def dying(self, clips, context="clip"):
        calls.append(len(clips))
        if len(calls) == 4:  # the shape probe, block 0 in two batches (stored), then block 1 dies
            raise KeyboardInterrupt("killed")
        return real(self, clips, context)

    monkeypatch.setattr(VideoEncoder, "embed", dying)
    with pytest.raises(KeyboardInterrupt):
        embed.embed_video_store(fault_samples, out, **SWIN)
    work = partial_path(out)
    _damage(work / "stage1/c.0.0.0.0", "flip")  # the stored block: found and rebuilt on resume
    with pytest.raises(StoreDamaged, match="stage1 rows 0..3"):
        open_video_store(work)
    calls.clear()
    monkeypatch.setattr(VideoEncoder, "embed", lambda self, c, context="clip": (calls.append(len(c)), real(self, c, context))[1])
    embed.embed_video_store(fault_samples, out, **SWIN)
    assert calls == [1, 2, 2, 2]
    assert _files(out) == _files(fault_clean)


def test_an_unrecorded_block_is_incomplete_not_damaged(fault_clean, copy_of):
    import zarr

    store = copy_of(fault_clean)
    g = zarr.open_group(str(store), mode="r+")
    sums = dict(g.attrs["sha256"])
    sums["stage1/c.1.0.0.0"] = None
    g.attrs["sha256"] = sums
    with pytest.raises(StoreIncomplete, match="unrecorded"):
        open_video_store(store)


# ---- one run at a time on a store ----

HOLD_LOCK = """
import sys, time
from affordtissue.io.lock import OutputLock
OutputLock(sys.argv[1]).acquire()
print("locked", flush=True)
time.sleep(600)
"""


def _subprocess_env() -> dict:
    import os

    src = str(Path(embed.__file__).resolve().parents[2])
    return dict(os.environ, PYTHONPATH=os.pathsep.join([src, os.environ.get("PYTHONPATH", "")]),
                OMP_NUM_THREADS="1", AFFORDTISSUE_THREADS="1")


def test_a_second_embed_on_a_locked_store_stops_at_once_naming_the_holder(fault_samples, fault_clean, tmp_path,
                                                                            capsys, encoder_calls):
    import os
    import signal
    import subprocess
    import sys

    from affordtissue.cli import main
    from affordtissue.io.lock import lock_path

    out = tmp_path / "video.zarr"
    params = _params_with(tmp_path, lambda p: (p["clip"].update(frames=4, stride=2, px=[32, 32]),
                                               p["targets"].update(px=[16, 16])))
    argv = ["embed-video", "--params", str(params), "--samples", str(fault_samples), "--encoder", "swin3d_t",
            "--context", "clip", "--out", str(out)]
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(out)], stdout=subprocess.PIPE, text=True,
                              env=_subprocess_env())
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("affordtissue embed-video: error: video store ") and len(err.strip().splitlines()) == 1
        assert f"{out} is being built by another run, pid {holder.pid} on host " in err, err
        assert str(lock_path(out)) in err
        assert encoder_calls == []  # stopped before the encoder was loaded or run
        assert not out.exists() and not partial_path(out).exists()
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait(timeout=30)
    # the killed holder's lock file is left behind, and blocks nothing: the kernel released it
    assert lock_path(out).exists()
    embed.embed_video_store(fault_samples, out, **SWIN)
    assert _files(out) == _files(fault_clean) and not lock_path(out).exists()


def test_the_store_is_locked_while_it_is_built(fault_samples, fault_clean, tmp_path, monkeypatch):
    import os

    from affordtissue.io.lock import LockHeld, lock_path

    out = tmp_path / "video.zarr"
    real, seen = VideoEncoder.embed, []

    def embed_and_try_again(self, clips, context="clip"):
        if not seen:  # the shape probe: the build has begun, the lock file names this process
            seen.append(json.loads(lock_path(out).read_text()))
            with pytest.raises(LockHeld, match=f"video store {out} is being built by another run, pid {os.getpid()} "):
                embed.embed_video_store(fault_samples, out, **SWIN)
        return real(self, clips, context)

    monkeypatch.setattr(VideoEncoder, "embed", embed_and_try_again)
    embed.embed_video_store(fault_samples, out, **SWIN)
    assert seen[0]["pid"] == os.getpid() and seen[0]["started"]
    assert _files(out) == _files(fault_clean)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["video.zarr"]  # no lock file, partial store or records
    # a build that fails lets go of the lock too
    monkeypatch.setattr(VideoEncoder, "embed", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt("killed")))
    shutil.rmtree(out)
    with pytest.raises(KeyboardInterrupt):
        embed.embed_video_store(fault_samples, out, **SWIN)
    assert not lock_path(out).exists()


@pytest.mark.slow
def test_a_torchrun_embed_holds_the_lock_on_rank_0(fault_samples, tmp_path):
    import subprocess
    import time

    from test_distributed import DRIVER, ROOT, torchrun

    from affordtissue.data.stores import records_path
    from affordtissue.io.lock import LockHeld, lock_path

    out, driver = tmp_path / "video.zarr", tmp_path / "driver.py"
    driver.write_text(DRIVER)
    log = tmp_path / "torchrun.log"
    with open(log, "w") as err:
        proc = subprocess.Popen(torchrun(2, driver, fault_samples, out, "--slow", 1.0), env=_subprocess_env(),
                                stdout=subprocess.DEVNULL, stderr=err, cwd=ROOT)
    try:
        deadline = time.monotonic() + 240
        while not records_path(partial_path(out)).is_dir():  # rank 0 has prepared the store
            assert proc.poll() is None, log.read_text()[-3000:]
            assert time.monotonic() < deadline, "the store was never prepared"
            time.sleep(0.05)
        holder = json.loads(lock_path(out).read_text())
        with pytest.raises(LockHeld, match=f"pid {holder['pid']} on host "):
            embed.embed_video_store(fault_samples, out, **SWIN)
        assert proc.wait(timeout=240) == 0, log.read_text()[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    assert holder["pid"] != proc.pid  # a worker of torchrun's, rank 0
    open_video_store(out)
    assert not lock_path(out).exists()


# ---- damaged or mismatched caches at their consumers (train, evaluate, predict) ----


def _project(tiny_run, tmp_path, **overrides):
    """A copy of the tiny run's caches and a params file naming them (`overrides` dotted)."""
    import yaml
    from conftest import tiny_params

    from affordtissue.config import apply_overrides

    stores = tmp_path / "embeddings"
    shutil.copytree(tiny_run.text_store, stores / "text" / tiny_run.text_store.name)
    shutil.copytree(tiny_run.video_store, stores / tiny_run.video_store.name)
    # the tiny run embedded in batches of 16: the same attributes, so a repair is byte-identical
    params = apply_overrides(tiny_params(), {"vision_encoder.batch_size": 16, **overrides})
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    return tmp_path / "params.yaml", stores


def _train(params, stores, tiny_run, out):
    from affordtissue.cli import main

    return main(["train", "--params", str(params), "--samples", str(tiny_run.samples), "--stores", str(stores),
                 "--out", str(out), "--live", ""])


def _evaluate(params, stores, tiny_run, checkpoint, out):
    from affordtissue.cli import main

    d = out.parent
    return main(["evaluate", "--params", str(params), "--samples", str(tiny_run.samples), "--stores", str(stores),
                 "--checkpoint", str(checkpoint), "--out", str(out), "--frames-out", str(d / "frames.csv"),
                 "--curve-out", str(d / "curve.csv"), "--predictions", str(d / "pred.npz"),
                 "--figure", str(d / "fig.png")])


@pytest.mark.parametrize("store,rel", [("video_swin3d_t_clip.zarr", "stage3/c.0.0.0.0"),
                                       ("video_swin3d_t_clip.zarr", "written/c.0"),
                                       ("text/minilm.zarr", "embeddings/c.0.0")])
def test_a_deleted_store_file_stops_train_and_evaluate_and_keeps_their_outputs(tiny_run, tmp_path, capsys,
                                                                                store, rel):
    from affordtissue.cli import main

    params, stores = _project(tiny_run, tmp_path)
    ckpt, metrics = tmp_path / "model.safetensors", tmp_path / "m" / "full.json"
    assert _train(params, stores, tiny_run, ckpt) == 0
    assert _evaluate(params, stores, tiny_run, ckpt, metrics) == 0
    before = {p: p.read_bytes() for p in (ckpt, metrics)}
    (stores / store / rel).unlink()
    capsys.readouterr()
    assert _train(params, stores, tiny_run, ckpt) == 2
    assert _evaluate(params, stores, tiny_run, ckpt, metrics) == 2
    err = capsys.readouterr().err
    assert err.count(f"{stores / store} is damaged") == 2 and rel in err
    assert {p: p.read_bytes() for p in before} == before  # the previous outputs stay as they were
    # the embed stage repairs the store, and training runs again, to the same weights
    cmd = (["embed-video", "--encoder", "swin3d_t", "--context", "clip", "--samples", str(tiny_run.samples)]
           if store.startswith("video") else ["embed-text", "--encoder", "minilm"])
    assert main([*cmd, "--params", str(params), "--out", str(stores / store)]) == 0
    assert _train(params, stores, tiny_run, ckpt) == 0 and ckpt.read_bytes() == before[ckpt]


def test_evaluate_refuses_a_store_other_than_the_one_the_checkpoint_trained_on(tiny_run, tmp_path, capsys):
    # The same samples embedded with a seed-1 random encoder: same encoder name, other features.
    params, stores = _project(tiny_run, tmp_path)
    store = stores / "video_swin3d_t_clip.zarr"
    shutil.rmtree(store)
    embed.embed_video_store(tiny_run.samples, store, **{**SWIN_TINY, "seed": 1})
    metrics = tmp_path / "m" / "full.json"
    assert _evaluate(params, stores, tiny_run, tiny_run.checkpoint, metrics) == 2
    err = capsys.readouterr().err
    assert "state_sha256: stored" in err and "seed: stored 1, expected 0" in err
    assert not metrics.exists()


@pytest.mark.parametrize("override,named", [
    ({"clip.px": [48, 48], "targets.px": [24, 24]}, "clip_size: stored [32, 32], expected [48, 48]"),
    ({"vision_encoder.seed": 1}, "seed: stored 0, expected 1"),
    ({"vision_encoder.stages.swin3d_t": [3]}, "stages: stored [2, 3], expected [3]"),
    ({"vision_encoder.amp": "none"}, "amp_requested: stored 'bf16', expected 'none'"),
])
def test_train_refuses_caches_made_with_other_settings_naming_the_attribute(tiny_run, tmp_path, capsys,
                                                                            override, named):
    params, stores = _project(tiny_run, tmp_path, **override)
    assert _train(params, stores, tiny_run, tmp_path / "model.safetensors") == 2
    err = capsys.readouterr().err
    assert named in err and "re-run the embed stages" in err
    assert not (tmp_path / "model.safetensors").exists()


SWIN_TINY = dict(name="swin3d_t", weights="none", stages=[2, 3], seed=0, context="clip", batch_size=16,
                 amp="bf16", clip_cfg=None)


@pytest.fixture(autouse=True)
def _tiny_clip(request):
    if "tiny_run" in request.fixturenames:
        SWIN_TINY["clip_cfg"] = request.getfixturevalue("tiny_run").configs["clip"]


def test_a_matching_pixels_checkpoint_is_accepted_with_params(tiny_run, tmp_path, capsys):
    import yaml

    from affordtissue.cli import main

    params, stores = _project(tiny_run, tmp_path, **{"vision_encoder.name": "pixels",
                                                     "vision_encoder.stages.pixels": [1]})
    embed.embed_video_store(tiny_run.samples, stores / "video_pixels_clip.zarr",
                            **{**SWIN_TINY, "name": "pixels", "stages": [1]})
    ckpt = tmp_path / "pixels.safetensors"
    assert _train(params, stores, tiny_run, ckpt) == 0
    ev = tiny_run.events[0]
    argv = ["predict", "--checkpoint", str(ckpt), "--video", ev.video, "--tool", ev.tool, "--action", ev.action,
            "--frames", "5", "--overlay", "none", "--params", str(params), "--out", str(tmp_path / "out")]
    assert main(argv) == 0, capsys.readouterr().err
    # and a params file naming another encoder is refused, naming it
    p = yaml.safe_load(params.read_text())
    p["vision_encoder"]["name"] = "swin3d_t"
    params.write_text(yaml.safe_dump(p))
    assert main([*argv[:-2], "--out", str(tmp_path / "out2"), "--overwrite"]) == 2
    assert "vision_encoder.name: checkpoint 'pixels', expected 'swin3d_t'" in capsys.readouterr().err


# ---- bad params and inputs: one line naming the key, exit 2 ----


def _params_with(tmp_path, edit):
    import yaml
    from conftest import repo_params

    p = repo_params()
    edit(p)
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(p))
    return path


def test_loaded_params_are_typed_and_read_only():
    import copy
    import pickle

    import yaml
    from conftest import REPO

    from affordtissue.config import (
        Params,
        apply_overrides,
        load_params,
        section,
        thaw,
        variant_params,
    )

    p = load_params(REPO / "params.yaml")
    assert isinstance(p, Params) and p == yaml.safe_load((REPO / "params.yaml").read_text())
    assert p.train == section(p, "train") and p.train.lr == p["train"]["lr"] and p.decoder == p["decoder"]
    with pytest.raises(AttributeError, match="no section or top-level key 'trian'"):
        p.trian
    for edit in (lambda: p.__setitem__("decoder", "cross_attn"), lambda: p["train"].update(lr=1.0),
                 lambda: p["ablations"]["seeds"].append(9), lambda: p["stores"]["video"].pop("pixels_clip")):
        with pytest.raises(TypeError, match="read-only: apply_overrides"):
            edit()
    edited = apply_overrides(p, {"train.lr": 0.5})  # an edited copy: validated, typed, read-only too
    assert isinstance(edited, Params) and edited.train.lr == 0.5 and p["train"]["lr"] != 0.5
    with pytest.raises(TypeError, match="read-only"):
        edited["train"]["epochs"] = 1
    assert type(copy.deepcopy(p)["train"]) is dict and type(thaw(edited)) is dict
    assert variant_params(p, "no_tool", 2)["train"]["seed"] == 2
    assert json.dumps(p, sort_keys=True) == json.dumps(copy.deepcopy(p), sort_keys=True)
    assert yaml.safe_load(yaml.safe_dump(p)) == p
    back = pickle.loads(pickle.dumps(p))  # how ablate's spawned workers receive it
    assert isinstance(back, Params) and back == p and back.train == p.train


@pytest.mark.parametrize("edit,message", [
    (lambda p: p["clip"].update(px=[112]), "clip.px = [112]: expected a list of 2 values"),
    (lambda p: p["clip"].update(frames=0), "clip.frames = 0: must be >= 1"),
    (lambda p: p.update(trian=p.pop("train")), "unknown sections ['trian']"),
    (lambda p: p["train"].pop("lr"), "params section 'train': missing keys ['lr']"),
    (lambda p: p["train"].update(lr="fast"), "train.lr = 'fast': expected a number"),
    (lambda p: p.update(decoder="unet"), "decoder = 'unet': choose one of ['adaln', 'cross_attn']"),
    (lambda p: p.update(device="gpu"), "device = 'gpu'"),
    (lambda p: p["data"].update(source="s3"), "data.source = 's3': choose one of ['synthetic', 'affordtissue', 'cholect50', 'manifest']"),
    (lambda p: p["stores"]["video"].update(x={"encoder": "vit", "context": "clip"}), "stores.video.x.encoder: unknown vision encoder 'vit'"),
    (lambda p: p["ablations"]["variants"].update(bad={"train.lrr": 1}), "ablations.variants.bad: override 'train.lrr'"),
    (lambda p: p["vision_encoder"]["weights"].update(resnet="none"), "vision_encoder.weights.resnet: unknown vision encoder 'resnet'"),
    (lambda p: p["stores"]["video"].pop("swin3d_t_clip"), "ablations.variants.vision_swin3d_t reads the swin3d_t/clip video store"),
    (lambda p: p["vision_encoder"].update(context="frame", name="pixels"), "vision_encoder pixels/frame: no video store"),
    (lambda p: p["ablations"].update(seeds=[0, 0]), "ablations.seeds = [0, 0]: seeds [0] repeat"),
    (lambda p: p["ablations"].update(seeds=[]), "ablations.seeds = []: expected at least one seed"),
    (lambda p: p["stores"]["video"].update(foo=p["stores"]["video"].pop("swin3d_t_clip")),
     "stores.video.foo: the key must be swin3d_t_clip"),
    (lambda p: p["stores"].update(video={}), "stores.video is empty"),
    (lambda p: p["model"].update(heads=5), "model.heads = 5: must divide model.dim = 96"),
])
def test_bad_params_are_one_line_naming_the_key(tmp_path, capsys, edit, message):
    from affordtissue.cli import main

    params = _params_with(tmp_path, edit)
    assert main(["baselines", "--params", str(params), "--samples", str(tmp_path / "none.h5"),
                 "--out", str(tmp_path / "b.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("affordtissue baselines: error: ") and message in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_numbers_written_as_yaml_strings_are_numbers(tmp_path):
    from affordtissue.config import load_params, section

    path = _params_with(tmp_path, lambda p: p["train"].update(lr="3e-3", weight_decay="5e-2"))
    assert "lr: 3e-3" in path.read_text().replace("'", "")  # YAML 1.1 reads 3e-3 as a string
    train = section(load_params(path), "train")
    assert train.lr == 0.003 and isinstance(train.lr, float) and train.weight_decay == 0.05


def test_verbose_shows_the_traceback(tmp_path, capsys):
    from affordtissue.cli import main

    params = _params_with(tmp_path, lambda p: p["clip"].update(frames=0))
    assert main(["-v", "baselines", "--params", str(params), "--samples", "x.h5", "--out", "b.json"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and "affordtissue baselines: error: " in err


def test_a_non_utf8_manifest_is_named(tmp_path, capsys):
    from affordtissue.data.manifest import ManifestError, load_manifest

    m = tmp_path / "m.csv"
    m.write_bytes(b"event_id,case_id\n\xff\xfe,x\n")
    with pytest.raises(ManifestError, match=r"m.csv: line 2: not UTF-8 text \(byte 0xff"):
        load_manifest(m)


def test_predict_every_zero_is_refused(tiny_run, tmp_path, capsys):
    from affordtissue.cli import main

    ev = tiny_run.events[0]
    assert main(["predict", "--checkpoint", str(tiny_run.checkpoint), "--video", ev.video, "--tool", ev.tool,
                 "--action", ev.action, "--every", "0", "--out", str(tmp_path / "out")]) == 2
    assert "--every must be >= 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_truncated_checkpoint_in_predict_is_one_line(tiny_run, tmp_path, capsys):
    from affordtissue.cli import main

    bad = tmp_path / "bad.safetensors"
    data = tiny_run.checkpoint.read_bytes()
    bad.write_bytes(data[: len(data) // 3])
    ev = tiny_run.events[0]
    assert main(["predict", "--checkpoint", str(bad), "--video", ev.video, "--tool", ev.tool,
                 "--action", ev.action, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "bad.safetensors" in err and len(err.strip().splitlines()) == 1


# ---- short videos: start padding is named ----


def test_start_padding_is_a_warning_naming_the_video_and_a_video_shorter_than_a_clip_says_so(tmp_path, caplog):
    import h5py
    from test_decode import event, write_mp4
    from test_decode import tiny_params as decode_params

    from affordtissue.data.manifest import write_manifest
    from affordtissue.pipeline.decode import decode_manifest

    short, early, late = (write_mp4(tmp_path / f"{name}.mp4", n) for name, n in (("short", 5), ("early", 40),
                                                                                   ("late", 40)))
    # clip: 4 frames at stride 2, a span of 7 frames; 4 test frames per event (3 in the short one's [1, 4))
    write_manifest([event(short, "s", 4, 1, "test"), event(early, "e", 20, 2, "test"),
                    event(late, "l", 35, 20, "test")], tmp_path / "m.csv")
    with caplog.at_level(logging.WARNING, logger="affordtissue.pipeline.decode"):
        counts = decode_manifest(tmp_path / "m.csv", tmp_path / "s.h5", decode_params(**{"sampling.min_pre_action": 2}))
    with h5py.File(tmp_path / "s.h5") as f:
        ids = [s.decode() for s in f["index"]["sample_id"][:]]
        frames = dict(zip(ids, f["frame_indices"][:].tolist()))
    # t0 1, 2, 3 of the short video: 3 + 2 + 2 context frames before frame 0; t0 2 and 4 of the early one: 2 + 1
    assert frames["s@1v0"] == [0, 0, 0, 1] and frames["s@3v0"] == [0, 0, 1, 3] and frames["e@2v0"] == [0, 0, 0, 2]
    warned = {r.getMessage().split(": ", 2)[1]: r.getMessage() for r in caplog.records if r.levelno == logging.WARNING}
    assert sorted(warned) == [str(early), str(short)], warned  # the late video needs no padding
    assert warned[str(short)] == (
        f"decode: {short}: 7 context frames of 3 of its 3 samples lie before its first frame 0 and repeat it "
        f"(start padding); the video has 5 frames, fewer than the 7 a clip spans (clip.frames 4 at clip.stride 2): "
        f"every sample from it is padded")
    assert "3 context frames of 2 of its 4 samples" in warned[str(early)] and "fewer than" not in warned[str(early)]
    assert counts["padded_frames"] == 10 and counts["padded_samples"] == 5


# ---- finite or stop: training ----


def _poisoned(tiny_run, split):
    """A copy of the tiny run's cached data whose first `split` sample has NaN features."""
    import dataclasses

    data = dataclasses.replace(tiny_run.data, feats=[f.clone() for f in tiny_run.data.feats])
    row = int(data.index.select(split, views=False)[0])
    data.feats[0][row] = float("nan")
    return data, str(data.index.columns["sample_id"][row])


def test_a_non_finite_loss_stops_train_in_one_line_and_keeps_the_checkpoint(tiny_run, tmp_path, capsys):
    params, stores = _project(tiny_run, tmp_path, **{"train.lr": 1e30})
    out = tmp_path / "model.safetensors"
    shutil.copy(tiny_run.checkpoint, out)
    before = out.read_bytes()
    assert _train(params, stores, tiny_run, out) == 2
    err = capsys.readouterr().err
    assert err.startswith("affordtissue train: error: ") and len(err.strip().splitlines()) == 1, err
    assert "training stopped at epoch 1, step " in err and "loss nan; lr " in err and "batch case" in err, err
    assert "features and targets finite" in err and "no checkpoint written" in err, err
    assert out.read_bytes() == before


def test_nan_features_stop_training_naming_the_step_and_the_sample(tiny_run):
    from conftest import TINY_MODEL, cfg_of

    from affordtissue.pipeline.train import TrainingDiverged, train_decoder

    data, sid = _poisoned(tiny_run, "train")
    with pytest.raises(TrainingDiverged, match=r"epoch 1, step \d+/\d+: loss nan; lr .*non-finite features") as e:
        train_decoder(data, "adaln", cfg_of("model", **TINY_MODEL), cfg_of("loss"), tiny_run.configs["train"], "cpu")
    assert sid in str(e.value) or "samples)" in str(e.value)


def test_a_nan_validation_loss_is_one_error_not_a_type_error(tiny_run):
    import dataclasses

    from conftest import TINY_MODEL, cfg_of

    from affordtissue.pipeline.train import TrainingDiverged, train_decoder

    data, _ = _poisoned(tiny_run, "val")
    cfg = dataclasses.replace(tiny_run.configs["train"], select_metric="loss", epochs=1)
    with pytest.raises(TrainingDiverged, match="epoch 1: validation loss nan .*non-finite logits"):
        train_decoder(data, "adaln", cfg_of("model", **TINY_MODEL), cfg_of("loss"), cfg, "cpu")


def _tree(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _set_params(params: Path, **dotted) -> None:
    import yaml

    from affordtissue.config import apply_overrides

    params.write_text(yaml.safe_dump(apply_overrides(yaml.safe_load(params.read_text()), dotted)))


def test_a_train_that_stops_leaves_the_previous_dvclive_beside_the_previous_checkpoint(tiny_run, tmp_path, capsys,
                                                                                         monkeypatch):
    from affordtissue.cli import main
    from affordtissue.pipeline import train

    params, stores = _project(tiny_run, tmp_path)
    ckpt, live = tmp_path / "model.safetensors", tmp_path / "dvclive" / "train"
    argv = ["train", "--params", str(params), "--samples", str(tiny_run.samples), "--stores", str(stores),
            "--out", str(ckpt), "--live", str(live)]
    assert main(argv) == 0
    before, ckpt_before = _tree(live), ckpt.read_bytes()
    assert Path("metrics.json") in before and Path("plots/metrics/val_loss.tsv") in before, sorted(before)
    assert json.loads(before[Path("metrics.json")])["step"] == tiny_run.configs["train"].epochs - 1

    def unchanged():
        assert _tree(live) == before and ckpt.read_bytes() == ckpt_before
        assert sorted(p.name for p in live.parent.iterdir()) == ["train"]  # no temporary folder left

    # a non-finite loss at the first step
    _set_params(params, **{"train.lr": 1e30})
    capsys.readouterr()
    assert main(argv) == 2 and "training stopped at epoch 1" in capsys.readouterr().err
    unchanged()
    # interrupted in epoch 2, after epoch 1 was logged
    _set_params(params, **{"train.lr": tiny_run.configs["train"].lr})
    real, calls = train.quick_metrics, []

    def interrupted(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt("killed")
        return real(*a, **k)

    monkeypatch.setattr(train, "quick_metrics", interrupted)
    with pytest.raises(KeyboardInterrupt):
        main(argv)
    unchanged()
    # killed after training, while the checkpoint is written
    monkeypatch.setattr(train, "quick_metrics", real)
    monkeypatch.setattr(train, "save_checkpoint", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt("killed")))
    with pytest.raises(KeyboardInterrupt):
        main(argv)
    unchanged()
    # a finished run replaces both, and removes the folder a SIGKILLed run left behind
    monkeypatch.undo()
    stale = live.with_name(".train.tmp-0badf00d")
    (stale / "plots").mkdir(parents=True)
    _set_params(params, **{"train.epochs": 3})
    assert main(argv) == 0
    after = _tree(live)
    assert json.loads(after[Path("metrics.json")])["step"] == 2 and after.keys() == before.keys()
    assert ckpt.read_bytes() != ckpt_before
    assert sorted(p.name for p in live.parent.iterdir()) == ["train"]


# ---- everything compared: samples, params and checkpoint ----


@pytest.mark.parametrize("stage", ["train", "evaluate", "ablate"])
def test_samples_decoded_with_other_params_are_refused_naming_each_key(tiny_run, tmp_path, capsys, stage):
    from affordtissue.cli import main

    params, stores = _project(tiny_run, tmp_path, **{"sampling.eval_bias": 3.0, "augment.hflip": 0.25})
    out = tmp_path / "m" / "out.json"
    if stage == "train":
        rc = _train(params, stores, tiny_run, tmp_path / "model.safetensors")
    elif stage == "evaluate":
        rc = _evaluate(params, stores, tiny_run, tiny_run.checkpoint, out)
    else:
        rc = main(["ablate", "--params", str(params), "--variant", "full", "--samples", str(tiny_run.samples),
                   "--stores", str(stores), "--out", str(out), "--runs-out", str(tmp_path / "runs.json")])
    assert rc == 2
    err = capsys.readouterr().err
    assert f"decoded samples {tiny_run.samples} does not match" in err and "re-run the decode stage" in err, err
    assert "sampling.eval_bias: stored 2.0, expected 3.0" in err and "augment.hflip: stored 0.5, expected 0.25" in err
    assert not out.exists() and not (tmp_path / "model.safetensors").exists()


def test_evaluate_refuses_params_the_checkpoint_was_not_trained_with(tiny_run, tmp_path, capsys):
    params, stores = _project(tiny_run, tmp_path, **{"clip.px": [48, 48], "targets.px": [24, 24],
                                                     "vision_encoder.seed": 3})
    metrics = tmp_path / "m" / "full.json"
    assert _evaluate(params, stores, tiny_run, tiny_run.checkpoint, metrics) == 2
    err = capsys.readouterr().err
    assert "checkpoint was trained with other settings" in err, err
    assert "clip.px: checkpoint [32, 32], expected [48, 48]" in err and "vision_encoder.seed: checkpoint 0, expected 3" in err
    assert not metrics.exists()


def test_evaluate_reads_every_input_before_it_writes(tiny_run, tmp_path, capsys):
    import csv as csv_

    params, stores = _project(tiny_run, tmp_path)
    synth = tmp_path / "synth"
    shutil.copytree(tiny_run.synth_dir, synth)
    p = __import__("yaml").safe_load(params.read_text())
    p["data"]["root"] = str(synth)
    params.write_text(__import__("yaml").safe_dump(p))
    d = tmp_path / "m"
    d.mkdir()
    outs = {d / n: b"old " + n.encode() for n in ("full.json", "frames.csv", "curve.csv", "pred.npz", "fig.png")}
    for path, data in outs.items():
        path.write_bytes(data)
    # the video of a test event is unreadable: only the figure reads it
    from conftest import import_synthetic

    manifest = import_synthetic(synth, tmp_path / "imported")
    with open(manifest, newline="") as f:
        test_video = next(r["video"] for r in csv_.DictReader(f) if r["split"] == "test")
    (manifest.parent / test_video).write_bytes(b"not a video")
    from affordtissue.cli import main

    assert main(["evaluate", "--params", str(params), "--samples", str(tiny_run.samples), "--stores", str(stores),
                 "--manifest", str(manifest), "--checkpoint", str(tiny_run.checkpoint),
                 "--out", str(d / "full.json"), "--frames-out", str(d / "frames.csv"), "--curve-out",
                 str(d / "curve.csv"), "--predictions", str(d / "pred.npz"), "--figure", str(d / "fig.png")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("affordtissue evaluate: error: ") and "cannot open video" in err, err
    assert {path: path.read_bytes() for path in outs} == outs  # nothing was rewritten


def test_predict_params_with_another_encoder_seed_are_refused(tiny_run, tmp_path, capsys):
    from affordtissue.cli import main

    params, _ = _project(tiny_run, tmp_path, **{"vision_encoder.seed": 1})
    ev = tiny_run.events[0]
    assert main(["predict", "--checkpoint", str(tiny_run.checkpoint), "--video", ev.video, "--tool", ev.tool,
                 "--action", ev.action, "--frames", "5", "--overlay", "none", "--params", str(params),
                 "--out", str(tmp_path / "out")]) == 2
    assert "vision_encoder.seed: checkpoint 0, expected 1" in capsys.readouterr().err


@pytest.mark.parametrize("content", ["pickle", "mixed"])
def test_a_pickled_object_as_weights_is_one_line(tiny_run, tmp_path, capsys, content):
    import collections
    import pickle

    from affordtissue.cli import main

    weights = tmp_path / "w.pth"
    if content == "pickle":
        weights.write_bytes(pickle.dumps(collections.Counter(a=1)))
    else:
        torch.save({"w": torch.zeros(2), "epoch": 3}, weights)
    params, _ = _project(tiny_run, tmp_path, **{"vision_encoder.weights.swin3d_t": str(weights)})
    with warnings.catch_warnings(record=True) as shown:  # what a user's terminal prints, pytest aside
        warnings.simplefilter("always")
        assert main(["embed-video", "--params", str(params), "--samples", str(tiny_run.samples), "--encoder",
                     "swin3d_t", "--context", "clip", "--out", str(tmp_path / "v.zarr")]) == 2
    assert not [str(w.message) for w in shown if "pickle" in str(w.message)], [str(w.message) for w in shown]
    err = capsys.readouterr().err
    assert err.startswith("affordtissue embed-video: error: ") and len(err.strip().splitlines()) == 1, err
    assert f"{weights}: " in err and ("a pickled object" in err if content == "pickle" else "holds a dict" in err)
    assert not (tmp_path / "v.zarr").exists()
