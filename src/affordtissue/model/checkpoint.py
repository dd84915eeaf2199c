"""Decoder checkpoints: safetensors weights with the model's arguments and the provenance of
the caches it was trained on in the metadata, and the checks a consumer runs against it.

`save_checkpoint` writes byte-identical files for identical weights and metadata (the header's
keys sorted; safetensors itself orders them by a hash map) with the umask's permissions, at a
temporary path renamed into place. `load_checkpoint` rebuilds the decoder from the file alone.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from affordtissue import __version__
from affordtissue.data.compat import differences
from affordtissue.io.atomic import write_bytes


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read (missing metadata, truncated, not safetensors)."""


class CheckpointMismatch(ValueError):
    """The checkpoint was trained on other encoders, weights, prompts or clip settings."""


def _canonical(data: bytes) -> bytes:
    """safetensors bytes with the JSON header's keys sorted (the tensor bytes are unchanged:
    their offsets are relative to the end of the header)."""
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n])
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # the format pads the header with spaces to 8 bytes
    return len(text).to_bytes(8, "little") + text + data[8 + n:]


def save_checkpoint(path, model, model_args: dict, meta: dict) -> None:
    """Weights as safetensors; model arguments and provenance in its metadata (atomically)."""
    from safetensors.torch import save

    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    data = save(state, metadata={"model_args": json.dumps(model_args, sort_keys=True),
                                 "meta": json.dumps(meta, sort_keys=True), "code_version": __version__})
    write_bytes(path, _canonical(data))


def read_metadata(path) -> dict:
    """(model_args, meta) of a checkpoint; CheckpointError naming the file when unreadable."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path} (run the train stage)")
    try:
        with safe_open(str(path), framework="pt") as f:
            md = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path}: not a readable safetensors checkpoint ({e}); it may be truncated: "
                              f"re-run the train stage") from None
    if "model_args" not in md:
        raise CheckpointError(f"{path}: not an AffordTissue checkpoint (no model_args metadata)")
    return json.loads(md["model_args"]), json.loads(md.get("meta", "{}"))


def load_checkpoint(path, device="cpu"):
    """Rebuild a decoder from a checkpoint alone: (model in eval mode, model_args, meta)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from affordtissue.model.decoders import build_decoder

    model_args, meta = read_metadata(path)
    model = build_decoder(**model_args)
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path}: weights unreadable ({e}); re-run the train stage") from None
    bad = [k for k, v in sorted(state.items()) if v.is_floating_point() and not bool(v.isfinite().all())]
    if bad:
        n = int((~state[bad[0]].isfinite()).sum())
        raise CheckpointError(f"{path}: weights are not finite: {bad[0]} has {n} NaN/inf values"
                              + (f" (and {len(bad) - 1} more tensors)" if len(bad) > 1 else "")
                              + "; re-run the train stage")
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the decoder its metadata describes: {e}") from None
    return model.to(device).eval(), model_args, meta


def checkpoint_meta(data, prompt_drop, history, train_cfg, region) -> dict:
    """Provenance a checkpoint carries: which caches, encoders, clip and prompt it was trained on,
    and the region rule (regions.RegionRule) its metrics were scored with."""
    best = next((h for h in reversed(history) if h.get("best")), history[-1])
    # The stores' per-file checksums stay with the stores; their attrs_sha256 names the build.
    video, text = ({k: v for k, v in a.items() if k != "sha256"} for a in (data.video_attrs, data.text_attrs))
    return {
        "video_store": video, "text_store": text,
        "prompt_drop": list(prompt_drop),
        "samples": {**data.index.attrs.get("params", {}), "targets": data.index.attrs.get("targets")},
        "samples_fingerprint": data.index.attrs.get("fingerprint"),
        "best_epoch": best["epoch"], "best": {k: v for k, v in best.items() if k.startswith("val_")},
        "train": asdict(train_cfg), "region": region.as_dict(), "fps": training_fps(data),
        "training_data": training_data(data),
    }


def training_data(data) -> dict:
    """What the decoder was trained on (its training split, original views): the data sources,
    the number of cases and events, the frame rates and the frame sizes (height, width)."""
    rows = data.index.select("train", views=False)
    col = data.index.columns
    per_event = json.loads(data.index.attrs.get("event_fps") or "{}")
    events = sorted(set(col["event_id"][rows]))
    return {"sources": sorted(set(map(str, col["source"][rows]))), "cases": len(set(col["case_id"][rows])),
            "events": len(events), "fps": sorted({float(per_event[e]) for e in events if e in per_event}),
            "frame_sizes": sorted({(int(h), int(w)) for h, w in data.index.frame_size[rows]})}


def data_warning(meta: dict, height: int, width: int, fps: float | None) -> str | None:
    """One line when a video is unlike the checkpoint's training data (another frame size or
    rate; the line says when that data was the synthetic benchmark only), else None."""
    td = meta.get("training_data")
    if not td:
        return "warning: the checkpoint does not record its training data; its predictions on this video are unvalidated"
    unlike = []
    sizes = [tuple(s) for s in td.get("frame_sizes") or []]
    if sizes and (int(height), int(width)) not in sizes:
        unlike.append(f"frame size {width}x{height} (WxH) vs trained " + ", ".join(f"{w}x{h}" for h, w in sizes[:3]))
    rates = td.get("fps") or []
    if fps and rates and float(fps) not in rates:
        unlike.append(f"{float(fps):g} fps vs trained " + ", ".join(f"{r:g}" for r in rates))
    if not unlike:
        return None
    if td.get("sources") == ["synthetic"]:
        unlike.append("it was trained on the synthetic benchmark only, never on real tissue")
    return ("warning: this video is unlike the checkpoint's training data (" + "; ".join(unlike) +
            f"; {td.get('cases')} cases of {', '.join(td.get('sources') or ['?'])}): treat its heatmaps as unvalidated")


def training_fps(data) -> float | list | None:
    """The frame rate the context's stride counted frames at: one value when every training
    event shares it (the predictor then resamples other videos to it), else the sorted list."""
    per_event = json.loads(data.index.attrs.get("event_fps") or "{}")
    rows = data.index.select("train", views=False)
    rates = sorted({per_event[e] for e in data.index.columns["event_id"][rows] if e in per_event})
    return rates[0] if len(rates) == 1 else (rates or None)


# ---- what a checkpoint was trained with ------------------------------------------------------


def clip_of_meta(meta: dict) -> dict:
    clip = (meta.get("samples") or {}).get("clip")
    if not clip:
        raise CheckpointMismatch("checkpoint metadata has no samples.clip (the decode settings it was "
                                 "trained on); it was saved without checkpoint.checkpoint_meta")
    if "px" not in clip:  # saved before clip.size became clip.px
        raise CheckpointMismatch(f"checkpoint metadata records samples.clip {sorted(clip)} without px (saved "
                                 f"before clip.size was renamed clip.px); re-run the train stage")
    return {"frames": int(clip["frames"]), "stride": int(clip["stride"]), "px": [int(v) for v in clip["px"]]}


def expectations(clip, v, t, prompt) -> dict:
    """The settings a checkpoint must have been trained with, as dotted keys, from the clip,
    vision_encoder (`v`), text_encoder (`t`) and prompt sections."""
    return {"clip.frames": clip.frames, "clip.stride": clip.stride, "clip.px": list(clip.px),
            "vision_encoder.name": v.name, "vision_encoder.context": v.context,
            "vision_encoder.weights": v.weights_for(v.name),
            "vision_encoder.seed": None if v.name == "pixels" else v.seed, "text_encoder.name": t.name,
            "prompt.drop": list(prompt.drop)}


def trained_settings(meta: dict) -> dict:
    """The checkpoint's settings under the same dotted keys as `expectations`."""
    clip, vs, ts = clip_of_meta(meta), meta.get("video_store") or {}, meta.get("text_store") or {}
    # The pixels control has no weights to name (its store says so in words).
    weights = "none" if vs.get("encoder") == "pixels" else vs.get("weights")
    return {"clip.frames": clip["frames"], "clip.stride": clip["stride"], "clip.px": clip["px"],
            "vision_encoder.name": vs.get("encoder"), "vision_encoder.context": vs.get("context", "clip"),
            "vision_encoder.weights": weights,
            # the encoder seed its store records (the pixels control records none)
            "vision_encoder.seed": None if vs.get("encoder") == "pixels" else vs.get("seed"),
            "text_encoder.name": ts.get("encoder"),
            "prompt.drop": list(meta.get("prompt_drop", []))}


def check_trained_with(meta: dict, model_args: dict, decoder: str, model, train) -> None:
    """CheckpointMismatch naming every key of `decoder` and the `model` and `train` sections the
    checkpoint records other values for (a checkpoint params.yaml no longer describes: re-run
    train)."""
    have = {"decoder": model_args.get("decoder"), **{f"model.{k}": model_args.get(k) for k in asdict(model)},
            **{f"train.{k}": v for k, v in (meta.get("train") or {}).items()}}
    want = {"decoder": decoder, **{f"model.{k}": v for k, v in asdict(model).items()},
            **{f"train.{k}": v for k, v in asdict(train).items()}}
    bad = differences(have, want, labels=("checkpoint", "params"))
    if bad:
        raise CheckpointMismatch("checkpoint was trained with other params than params.yaml has (re-run the train "
                                 "stage):\n  " + "\n  ".join(bad))


def check_expectations(meta: dict, expect: dict | None) -> None:
    """CheckpointMismatch naming every dotted setting of `expect` the checkpoint differs on."""
    if not expect:
        return
    have = trained_settings(meta)
    unknown = sorted(set(expect) - set(have))
    if unknown:
        raise ValueError(f"cannot check {unknown}; checkable settings: {sorted(have)}")
    bad = differences(have, expect, labels=("checkpoint", "expected"))
    if bad:
        raise CheckpointMismatch("checkpoint was trained with other settings:\n  " + "\n  ".join(bad))
