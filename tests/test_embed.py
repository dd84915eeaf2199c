"""The embed stages: stores round-trip, cached features equal live ones, crash-resume, refusals."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import yaml
from conftest import repo_params, text_args

from affordtissue.config import ClipConfig, apply_overrides
from affordtissue.constants import PAIRS
from affordtissue.data.prompts import PROMPT_VARIANTS, prompt_row
from affordtissue.data.samples import (
    INT_COLUMNS,
    STR_COLUMNS,
    fingerprint,
    read_clips,
    write_frames,
)
from affordtissue.data.stores import (
    StoreIncomplete,
    StoreMismatch,
    open_text_store,
    open_video_store,
    partial_path,
)
from affordtissue.encoders.video import VideoEncoder, load_video_encoder
from affordtissue.pipeline import embed

torch.set_num_threads(1)
CLIP = ClipConfig(frames=4, stride=2, px=(32, 32))
N = 6


def write_decoded(path: Path, n: int = N, clip: ClipConfig = CLIP, seed: int = 0) -> Path:
    """A tiny decoded store in the layout of samples.py's docstring."""
    rng = np.random.default_rng(seed)
    t, (h, w) = clip.frames, clip.px
    ids = [f"s{i:03d}" for i in range(n)]
    params = {"clip": {"frames": clip.frames, "stride": clip.stride, "px": list(clip.px)}}
    with h5py.File(path, "w") as f:
        # smooth-ish frames (a moving gradient + noise), not pure noise
        yy, xx = np.mgrid[0:h, 0:w]
        base = np.stack([(xx * 4 + i * 9 + k * 3) % 256 for i in range(n) for k in range(t)]).reshape(n, t, h, w)
        clips = np.stack([base, (base + yy * 3) % 256, 255 - base], -1) + rng.integers(0, 20, (n, t, h, w, 3))
        clips = np.clip(clips, 0, 255).astype(np.uint8)
        write_frames(f, clips.reshape(n * t, h, w, 3), np.arange(n * t).reshape(n, t))
        f["heatmaps"] = rng.random((n, 8, 8)).astype(np.float16)
        f["polygons"] = rng.random((n, 4, 2)).astype(np.float32) * 100
        f["centroids"] = rng.random((n, 2)).astype(np.float32) * 100
        f["sigmas"] = np.full(n, 5, np.float32)
        f["frame_size"] = np.tile(np.array([[120, 160]], np.int32), (n, 1))
        f["frame_indices"] = np.tile(np.arange(t, dtype=np.int32) * clip.stride, (n, 1))
        idx = f.create_group("index")
        for c in STR_COLUMNS:
            idx[c] = np.array(ids if c == "sample_id" else ["x"] * n, dtype=h5py.string_dtype())
        for c in INT_COLUMNS:
            idx[c] = np.arange(n, dtype=np.int64) % len(PAIRS) if c == "pair" else np.zeros(n, np.int64)
        f.attrs["params"] = json.dumps(params)
        f.attrs["code_version"] = "test"
        f.attrs["fingerprint"] = fingerprint(ids, params)
    return path


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    return write_decoded(tmp_path_factory.mktemp("decoded") / "samples.h5")


SWIN = dict(name="swin3d_t", weights="none", stages=[1, 2], seed=0, context="clip", batch_size=2,
            amp="none", clip_cfg=CLIP, device="cpu", shard_rows=4)


def _files(store: Path) -> dict:
    return {str(p.relative_to(store)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(store.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def clean(samples, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "video.zarr"
    embed.embed_video_store(samples, out, **SWIN)
    return out


def test_video_store_layout_and_attrs(clean, samples):
    feats, attrs = open_video_store(clean, {"encoder": "swin3d_t", "context": "clip"})
    # 2C channels: the mean over time and the last step (encoders.common.pool_time)
    assert [f.shape for f in feats] == [(N, 2 * 96, 8, 8), (N, 2 * 192, 4, 4)]
    assert all(f.dtype == np.float16 and np.isfinite(f).all() and np.abs(f).sum(axis=(1, 2, 3)).all() for f in feats)
    with h5py.File(samples) as f:
        assert attrs["fingerprint"] == f.attrs["fingerprint"]
    assert attrs["complete"] is True and attrs["stages"] == [1, 2] and attrs["dtype"] == "float16"
    assert attrs["weights_sha256"] == "random-init seed 0" and attrs["clip_frames"] == 4
    assert attrs["clip_size"] == [32, 32] and attrs["clip_stride"] == 2 and attrs["code_version"].startswith("0.")
    assert not partial_path(clean).exists()
    # flat chunk keys, one file per shard: 2 stage arrays x 2 shards + 2 mask chunks + 4 zarr.json
    files = _files(clean)
    assert all("/" not in k.split("/", 1)[-1] for k in files), list(files)
    assert len(files) == 10, list(files)


def test_cached_features_equal_live_features(clean, samples):
    feats, attrs = open_video_store(clean)
    enc = load_video_encoder("swin3d_t", "none", attrs["stages"], seed=0)
    rows = [0, 3, 5]
    live = enc.embed(read_clips(samples, 0, N)[rows], attrs["context"])
    for cached, f in zip(feats, live):
        np.testing.assert_allclose(cached[rows].astype(np.float32), f.numpy(), rtol=2e-3, atol=2e-3)


def test_killed_run_resumes_to_the_clean_store(clean, samples, tmp_path, monkeypatch):
    out = tmp_path / "video.zarr"
    real, calls = VideoEncoder.embed, []

    def dying(self, clips, context="clip"):
        calls.append(len(clips))
        if len(calls) == 4:  # shape probe, block [0, 4) in 2 batches (stored), then block [4, 6) dies
            raise KeyboardInterrupt("killed")
        return real(self, clips, context)

    monkeypatch.setattr(VideoEncoder, "embed", dying)
    with pytest.raises(KeyboardInterrupt):
        embed.embed_video_store(samples, out, **SWIN)
    work = partial_path(out)
    assert work.exists() and not out.exists()
    with pytest.raises(StoreIncomplete, match="4/6 rows written") as err:
        open_video_store(work)
    assert "resume" in str(err.value)

    # a process killed inside a chunk write leaves Zarr's temporary file (c.<hex>.partial)
    leftover = work / "written" / "c.0123456789abcdef0123456789abcdef.partial"
    leftover.write_bytes(b"")
    calls.clear()
    monkeypatch.setattr(VideoEncoder, "embed", lambda self, c, context="clip": (calls.append(len(c)), real(self, c, context))[1])
    embed.embed_video_store(samples, out, **SWIN)
    assert calls == [1, 2]  # the shape probe, then only the unwritten block
    assert _files(out) == _files(clean)  # byte-identical to the clean run, attrs included


def test_other_params_rebuild_from_scratch(samples, tmp_path, monkeypatch):
    out = tmp_path / "video.zarr"
    real, calls = VideoEncoder.embed, []

    def dying(self, clips, context="clip"):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt("killed")
        return real(self, clips, context)

    monkeypatch.setattr(VideoEncoder, "embed", dying)
    with pytest.raises(KeyboardInterrupt):
        embed.embed_video_store(samples, out, **SWIN)
    monkeypatch.setattr(VideoEncoder, "embed", real)
    other = {**SWIN, "seed": 1}
    embed.embed_video_store(samples, out, **other)
    ref = tmp_path / "ref.zarr"
    embed.embed_video_store(samples, ref, **other)
    assert _files(out) == _files(ref)
    assert open_video_store(out)[1]["weights_sha256"] == "random-init seed 1"


def test_stale_store_is_refused_with_its_reasons(clean):
    with pytest.raises(StoreMismatch) as err:
        open_video_store(clean, {"fingerprint": "0123abcd", "context": "frame", "encoder": "swin3d_t"})
    msg = str(err.value)
    assert str(clean) in msg and "fingerprint" in msg and "0123abcd" in msg
    assert "context: stored 'clip', expected 'frame'" in msg and "encoder" not in msg.split("\n", 1)[1]
    with pytest.raises(StoreMismatch, match="clip_frames: stored 4, expected 32"):
        open_video_store(clean, {"clip_frames": 32})
    with pytest.raises(FileNotFoundError, match="embed_video"):
        open_video_store(clean.parent / "absent.zarr")


def test_clip_params_must_match_the_decoded_store(samples, tmp_path):
    with pytest.raises(ValueError, match="re-run decode"):
        embed.embed_video_store(samples, tmp_path / "v.zarr", **{**SWIN, "clip_cfg": ClipConfig(frames=8, stride=2, px=(32, 32))})
    with pytest.raises(ValueError, match="stride"):
        embed.embed_video_store(samples, tmp_path / "v.zarr", **{**SWIN, "clip_cfg": ClipConfig(frames=4, stride=3, px=(32, 32))})


def test_frame_context_and_pixels(samples, tmp_path):
    out = tmp_path / "pixels.zarr"
    embed.embed_video_store(samples, out, **{**SWIN, "name": "pixels", "stages": [0], "context": "frame"})
    (px,), attrs = open_video_store(out, {"context": "frame", "encoder": "pixels"})
    assert px.shape == (N, 6, 4, 4) and attrs["input_frames"] == 2
    # frame context = the last frame twice: both halves of the channels are equal
    np.testing.assert_array_equal(px[:, :3], px[:, 3:])


def test_text_store_rows_follow_prompt_row(tmp_path):
    out = tmp_path / "text.zarr"
    embed.embed_text_store(out, **text_args("none"))
    emb, attrs = open_text_store(out, {"encoder": "none"})
    assert emb.shape == (len(PAIRS) * len(PROMPT_VARIANTS), 1) and emb.dtype == np.float32
    assert attrs["keys"][prompt_row(3, ("action",))] == "grasp-grasper|no_action"
    assert "act on the tissue" in attrs["prompts"][prompt_row(3, ("action",))]
    assert attrs["complete"] is True and attrs["code_version"]
    with pytest.raises(StoreMismatch, match="encoder: stored 'none', expected 'minilm'"):
        open_text_store(out, {"encoder": "minilm"})


def test_incomplete_text_store_is_refused(tmp_path):
    import zarr

    out = tmp_path / "text.zarr"
    embed.embed_text_store(out, **text_args("none"))
    zarr.open_group(str(out), mode="r+").attrs["complete"] = False
    with pytest.raises(StoreIncomplete, match="incomplete"):
        open_text_store(out)


def test_cli_embeds_both_stores(samples, tmp_path):
    from affordtissue.cli import main

    params = apply_overrides(repo_params(), {
        "device": "cpu", "clip.frames": 4, "clip.stride": 2, "clip.px": [32, 32], "text_encoder.name": "none",
        "vision_encoder.name": "r3d_18",
        "vision_encoder.weights": {**repo_params()["vision_encoder"]["weights"], "r3d_18": "none", "swin3d_t": "none"},
        "stores.video": {**repo_params()["stores"]["video"], "r3d_18_clip": {"encoder": "r3d_18", "context": "clip"}},
        "vision_encoder.amp": "bf16", "vision_encoder.batch_size": 4,
        "vision_encoder.stages.r3d_18": [3], "vision_encoder.stages.swin3d_t": [2], "vision_encoder.stages.pixels": [0],
        # every stride-8 grid at 32 px is 4x4: 32x32 heatmaps (load_params checks the token grid)
        "vision_encoder.stages.efficientnet_lite0": [2], "targets.px": [32, 32]})
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    video, text = tmp_path / "v.zarr", tmp_path / "t.zarr"
    assert main(["embed-video", "--params", str(tmp_path / "params.yaml"), "--samples", str(samples),
                 "--context", "frame", "--out", str(video)]) == 0
    assert main(["embed-text", "--params", str(tmp_path / "params.yaml"), "--encoder", "none", "--out", str(text)]) == 0
    (f,), attrs = open_video_store(video, {"encoder": "r3d_18", "context": "frame", "amp": "bf16"})
    assert f.shape == (N, 2 * 256, 4, 4) and attrs["batch_size"] == 4  # pool_time: mean + last
    assert open_text_store(text)[0].shape == (18, 1)


def test_the_text_stores_are_derived_from_params(tmp_path, caplog):
    """embed-text --out-dir builds the main model's and every ablation variant's text store, keeps
    current ones, rebuilds damaged ones and removes those no params name."""
    import logging

    from affordtissue.cli import main
    from affordtissue.config import text_encoders_needed

    params = apply_overrides(repo_params(), {"device": "cpu", "text_encoder.name": "none", "ablations.variants":
                                             {"full": {}, "no_language": {"text_encoder.name": "none"}}})
    assert text_encoders_needed(params) == ["minilm", "none"]  # the base of the matrix is MiniLM
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(params))
    out = tmp_path / "text"
    (out / "siglip2.zarr").mkdir(parents=True)  # left from another configuration
    assert main(["embed-text", "--params", str(path), "--out-dir", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["minilm.zarr", "none.zarr"]
    before = _files(out / "minilm.zarr")
    (out / "none.zarr" / "zarr.json").unlink()
    with caplog.at_level(logging.INFO, logger="affordtissue"):
        assert main(["embed-text", "--params", str(path), "--out-dir", str(out)]) == 0
    assert "text store " + str(out / "minilm.zarr") + " is complete, current and verified; kept" in caplog.text
    assert _files(out / "minilm.zarr") == before
    assert open_text_store(out / "none.zarr")[1]["encoder"] == "none"  # rebuilt


def test_efficientnet_store_is_byte_identical_when_rebuilt(samples, tmp_path):
    lite = {**SWIN, "name": "efficientnet_lite0", "weights": "imagenet", "stages": [1, 2]}
    a, b, c = tmp_path / "a.zarr", tmp_path / "b.zarr", tmp_path / "c.zarr"
    embed.embed_video_store(samples, a, **lite)
    embed.embed_video_store(samples, b, **lite)
    assert _files(a) == _files(b)
    embed.embed_video_store(samples, c, **{**lite, "batch_size": 3})   # other batches, same features
    assert {k: v for k, v in _files(a).items() if k != "zarr.json"} == {k: v for k, v in _files(c).items() if k != "zarr.json"}
    feats, attrs = open_video_store(a, {"encoder": "efficientnet_lite0", "context": "clip"})
    assert [f.shape for f in feats] == [(N, 2 * 24, 8, 8), (N, 2 * 40, 4, 4)]
    assert attrs["weights"] == "imagenet" and attrs["mean"] == [0.5] * 3 and len(attrs["weights_sha256"]) == 64
    # the frame context: the target frame alone, so the time mean equals the last step
    embed.embed_video_store(samples, tmp_path / "f.zarr", **{**lite, "context": "frame"})
    (f1, _), _ = open_video_store(tmp_path / "f.zarr", {"context": "frame"})
    np.testing.assert_array_equal(f1[:, :24], f1[:, 24:])
