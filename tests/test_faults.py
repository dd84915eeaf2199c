"""Faults a run must notice rather than compute on: each section covers one kind of damage."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from affordtissue import embed
from affordtissue.encoders.video import VideoEncoder
from affordtissue.stores import (
    StoreDamaged, StoreIncomplete, StoreMismatch, open_text_store, open_video_store, partial_path,
    write_text_store,
)
from test_embed import N, SWIN, _files, write_decoded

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
    embed.embed_text_store(out, name="none")  # all-zero embeddings: Zarr stores no chunk file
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
    embed.embed_text_store(out, name="none")
    (out / rel).unlink()
    with pytest.raises(StoreDamaged, match="is missing") as err:
        open_text_store(out)
    assert str(out) in str(err.value) and rel in str(err.value) and "embed-text" in str(err.value)


def test_altered_attributes_are_damage(tmp_path, fault_clean, fault_samples, copy_of):
    out = tmp_path / "text.zarr"
    embed.embed_text_store(out, name="none")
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
    embed.embed_text_store(ref, name="none")
    embed.embed_text_store(out, name="none")
    (out / "zarr.json").unlink()
    with pytest.raises(StoreDamaged, match="zarr.json"):
        open_text_store(out)
    embed.embed_text_store(out, name="none")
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
    with caplog.at_level(logging.INFO, logger="affordtissue.embed"):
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
    with caplog.at_level(logging.INFO, logger="affordtissue.embed"):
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
