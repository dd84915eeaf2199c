"""Hugging Face models by hub id: `hf-<org>--<repo>` is hub id org/repo ('/' written '--', as
names are paths and DVC keys), loaded with transformers' `from_pretrained` from a local
`save_pretrained` folder or from the hub at a pinned revision (`hub@<revision>`), into the
Hugging Face cache unless offline (encoders.weights.offline()).

`resolve` finds the snapshot (one line naming FETCH_COMMAND when it is not here and may not be
fetched); the text encoders use it for hf- text models (text.py). A vision or video model's last
hidden state is cut to its patch tokens (the prefix tokens, CLS and registers, dropped),
reshaped to (time, h, w), resized to the stride's ceil(px / stride) grid where it differs and
time pooled (`common.pool_time`): one stage, at the patch's stride (stage k: 2^(k+1); patch 14
counts as 16).

Input: video models (a config with `tubelet_size`: VideoMAE, V-JEPA 2) see the clip, its frames
resampled (nearest, the target frame last) to the model's num_frames where its position table
fixes it (VideoMAE), else to a whole number of tubelets; image models (DINOv2...) see every
frame. Frames keep clip.px (resized up to a multiple of the patch) for models that interpolate
their position embeddings, else are resized to the config's image_size. Mean and std are the
folder's preprocessor_config.json (image_mean, image_std), else ImageNet's.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from affordtissue.constants import (
    feature_grid,
    hf_cache_dir,
    hf_vision_config,
    hf_weights,
    hub_model,
    stage_of_stride,
)
from affordtissue.encoders.common import pool_time, state_sha256
from affordtissue.encoders.weights import (
    FETCH_COMMAND,
    EncoderWeightsMissing,
    file_sha256,
    offline,
    offline_reason,
)

log = logging.getLogger(__name__)

IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
# Model types whose position embeddings follow the input size (interpolated, or rotary).
INTERPOLATING = ("dinov2", "dinov2_with_registers", "dinov3_vit", "vjepa2")
# Model types with a fixed table of positions over num_frames x image_size.
FIXED_FRAMES = ("videomae",)


def weight_files(folder: Path) -> list[Path]:
    files = sorted(folder.glob("*.safetensors")) or sorted(folder.glob("*.bin"))
    if not files:
        raise EncoderWeightsMissing(f"no *.safetensors or *.bin weight files in {folder}")
    return files


def resolve(name: str, weights: str, param: str) -> dict:
    """Where hf- encoder `name`'s files are: {"source", "folder", "hub_id", "hub_revision",
    "revision_requested", "kw"} (kw: from_pretrained's revision and cache arguments).

    weights is a save_pretrained folder or hub@<revision>; the hub's config.json is fetched (so a
    branch resolves to its commit, and the weights follow at that commit) unless offline."""
    from huggingface_hub import hf_hub_download

    kind, rev = hf_weights(weights)
    hub_id = hub_model(name)
    if kind == "folder":
        folder = Path(weights)
        if not (folder / "config.json").is_file():
            raise EncoderWeightsMissing(f"{param} = {weights!r}: not a folder with a config.json (save one with "
                                        f"model.save_pretrained(folder)), nor hub@<revision>")
        return {"source": str(folder), "folder": folder, "hub_id": hub_id, "hub_revision": "local folder",
                "revision_requested": "local folder", "kw": {"local_files_only": True}}
    if kind != "hub":
        raise EncoderWeightsMissing(f"{param} = {weights!r}: an hf- encoder needs hub@<revision> or a folder")
    cache = hf_cache_dir()
    try:
        config = Path(hf_hub_download(hub_id, "config.json", revision=rev, cache_dir=cache,
                                      local_files_only=offline()))
    except Exception as e:  # LocalEntryNotFoundError, RevisionNotFoundError, HFValidationError, connection errors
        how = (f"{offline_reason()}: on a connected machine run `{FETCH_COMMAND}`, then copy {cache} "
               f"(HF_HUB_CACHE, or HF_HOME/hub) to the same place here" if offline() else
               "the download failed (no connection? set AFFORDTISSUE_OFFLINE=1 on machines without one)")
        raise EncoderWeightsMissing(f"{param} = {weights!r}: {hub_id} at revision {rev} is not in the Hugging Face "
                                    f"cache {cache} and {how}; or set it to a save_pretrained folder "
                                    f"({type(e).__name__})") from None
    return {"source": hub_id, "folder": config.parent, "hub_id": hub_id, "hub_revision": config.parent.name,
            "revision_requested": rev,
            "kw": {"revision": config.parent.name, "cache_dir": str(cache), "local_files_only": offline()}}


def load_model(where: dict, param: str, cls=None):
    """(model, loading info) of a resolved snapshot through `cls` (AutoModel by default)."""
    from transformers import AutoModel
    from transformers.utils import logging as hf_logging

    level = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()
    try:
        net, loading = (cls or AutoModel).from_pretrained(where["source"], output_loading_info=True, **where["kw"])
    except OSError as e:  # a file the cache lacks (offline) or the download failed
        raise EncoderWeightsMissing(f"{param}: {where['hub_id']} ({where['folder']}): {str(e).splitlines()[0]}; "
                                    f"run `{FETCH_COMMAND}` on a connected machine") from None
    finally:
        hf_logging.set_verbosity(level)
    if loading.get("missing_keys") or loading.get("mismatched_keys"):
        raise ValueError(f"{where['folder']}: the checkpoint lacks weights of {type(net).__name__}: missing "
                         f"{sorted(loading.get('missing_keys', []))[:5]}, mismatched "
                         f"{list(loading.get('mismatched_keys', []))[:5]}")
    return net.eval(), loading


def record(where: dict, net, weights: str) -> dict:
    """What a store records of an hf- model: hub id, requested and resolved revision, weight hashes."""
    import transformers

    files = weight_files(where["folder"])
    return {"weights": str(weights), "hub_id": where["hub_id"], "hub_revision": where["hub_revision"],
            "revision": f"{where['hub_id']} @ {where['hub_revision']}",
            "revision_requested": where["revision_requested"], "weights_sha256": file_sha256(files),
            "weight_files": [f.name for f in files], "class": type(net).__name__,
            "model_type": net.config.model_type, "transformers": transformers.__version__}


def _norm(folder: Path) -> tuple[tuple, tuple]:
    path = folder / "preprocessor_config.json"
    if path.is_file():
        p = json.loads(path.read_text())
        if p.get("image_mean") and p.get("image_std"):
            return tuple(float(v) for v in p["image_mean"]), tuple(float(v) for v in p["image_std"])
    return IMAGENET_MEAN, IMAGENET_STD


def _int(v) -> int:
    return int(v[0] if isinstance(v, (list, tuple)) else v)


class HFStages(nn.Module):
    """A transformers vision or video model as one time-pooled stage: (B, 3, T, H, W) -> [(B, 2D, h, w)]."""

    def __init__(self, net, name: str, stage: int):
        super().__init__()
        cfg = net.config
        vc = hf_vision_config(cfg.to_dict())
        self.net, self.name, self.stage = net, name, stage
        self.patch = _int(vc["patch_size"])
        self.tubelet = int(vc.get("tubelet_size") or 0)   # 0: an image model, run per frame
        self.frames = int(vc.get("num_frames") or 0) if cfg.model_type in FIXED_FRAMES else 0
        self.size = None if cfg.model_type in INTERPOLATING else _int(vc.get("image_size") or 224)
        self.video_arg = "pixel_values_videos" if cfg.model_type == "vjepa2" else "pixel_values"

    def describe(self) -> str:
        frames = ("every frame" if not self.tubelet else
                  f"the clip resampled to {self.frames} frames (the model's num_frames)" if self.frames else
                  f"the clip padded to whole tubelets of {self.tubelet} frames")
        size = f"frames resized to {self.size}x{self.size} (its image_size)" if self.size else \
            f"frames at clip.px, resized up to a multiple of the patch {self.patch}"
        return (f"{frames}; {size}; last hidden state patch tokens as a (time, h, w) grid, resized bilinearly "
                f"to the stride-{2 ** (self.stage + 1)} grid ceil(px / {2 ** (self.stage + 1)})")

    def forward(self, x):
        b, c, t, h, w = x.shape
        if self.tubelet:
            n = self.frames or self.tubelet * math.ceil(t / self.tubelet)
            idx = torch.linspace(0, t - 1, n, device=x.device).round().long()  # the target frame last
            x = x[:, :, idx]
        frames = x.permute(0, 2, 1, 3, 4).reshape(-1, c, h, w)               # (B*T', 3, H, W)
        size = (self.size, self.size) if self.size else tuple(self.patch * math.ceil(s / self.patch) for s in (h, w))
        if tuple(frames.shape[-2:]) != size:
            frames = F.interpolate(frames, size=size, mode="bilinear", align_corners=False)
        gh, gw = size[0] // self.patch, size[1] // self.patch
        if self.tubelet:
            tt = frames.shape[0] // b
            out = self.net(**{self.video_arg: frames.view(b, tt, c, *size)})
            tt //= self.tubelet
        else:
            out = self.net(pixel_values=frames)
            tt = t
        tokens = out.last_hidden_state                                       # (B', prefix + T*gh*gw, D)
        per = tokens.shape[1] - (tt * gh * gw if self.tubelet else gh * gw)
        y = tokens[:, per:].float().reshape(b, tt, gh, gw, -1).permute(0, 1, 4, 2, 3)   # (B, T, D, gh, gw)
        grid = feature_grid(self.name, self.stage, (h, w))
        if (gh, gw) != grid:
            y = F.interpolate(y.flatten(0, 1), size=grid, mode="bilinear", align_corners=False).view(b, tt, -1, *grid)
        return [pool_time(y.transpose(1, 2))]                                # (B, 2D, h, w)


def build(name: str, weights: str, stages, seed: int):
    """(backbone returning `stages`, weights info, (mean, std), parameters of the full network)."""
    param = f"vision_encoder.weights.{name}"
    where = resolve(name, weights, param)
    net, _ = load_model(where, param)
    info = record(where, net, weights)
    vc = hf_vision_config(net.config.to_dict())
    if "patch_size" not in vc:
        raise ValueError(f"{name}: {type(net).__name__} has no patch_size; not a ViT-style vision or video model")
    have = stage_of_stride(_int(vc["patch_size"]))
    if list(stages) != [have]:
        raise ValueError(f"{name}: stages {list(stages)} not available; choose from [{have}] (patch {_int(vc['patch_size'])})")
    backbone = HFStages(net, name, have)
    info.update(state_sha256=state_sha256(net), native_strides={f"stage{have}": backbone.patch},
                input=backbone.describe())
    return backbone, info, _norm(where["folder"]), sum(p.numel() for p in net.parameters())
