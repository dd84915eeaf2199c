"""Frozen vision encoders returning multi-scale feature maps, built from the encoder table
(constants.VISION_TABLE): swin3d_t and r3d_18 (torchvideo.py), efficientnet_lite0/1/2 (per
frame, ImageNet weights: frame.py), pixels (pixels.py), timm-<architecture> (timmnet.py) and
hf-<org>--<repo> (hf.py). `load_video_encoder` is the one entry;
VideoEncoder the one interface (preprocessing, context frames, autocast) every stage shares.
"""

from __future__ import annotations

import logging

import numpy as np
import torch
import torch.nn as nn

from affordtissue.constants import vision_entry, vision_spec
from affordtissue.encoders.common import context_clip, preprocess
from affordtissue.io.amp import autocast, resolve_amp

log = logging.getLogger(__name__)



class VideoEncoder(nn.Module):
    """A frozen backbone returning `stages` feature maps, finest first, each (B, C, h, w) float32."""

    def __init__(self, backbone: nn.Module, name: str, stages, amp: str, device, info: dict, mean, std):
        super().__init__()
        self.amp_requested = str(amp)
        amp = resolve_amp(amp, device)  # auto -> bf16 | fp16 | none for this device
        self.backbone = backbone.to(device).eval().requires_grad_(False)
        self.name, self.stages, self.amp = name, list(stages), amp
        self.t0_patch = vision_spec(name).t0_patch
        self.device = torch.device(device)
        self.mean, self.std = tuple(mean), tuple(std)
        self.info = {
            **info, "encoder": name, "stages": self.stages, "amp": amp, "amp_requested": self.amp_requested,
            "params": sum(p.numel() for p in self.backbone.parameters()),
            "preprocessing": (
                f"uint8 RGB (B,T,H,W,3) -> float /255, normalise mean {list(self.mean)} std {list(self.std)} "
                f"-> (B,3,T,H,W); time pooled features (B,2C,h,w): mean over time and the last step"
                + (f"; clip context: the target frame fills the last temporal patch ({self.t0_patch} "
                   f"frames; the oldest {self.t0_patch - 1} context frame(s) dropped)" if self.t0_patch > 1 else "")
            ),
            "t0_patch": self.t0_patch, **({"input": info["input"]} if "input" in info else {}),
            "mean": list(self.mean), "std": list(self.std),
        }
        self.eval()

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(B, 3, T, H, W) normalised float -> [(B, C_k, h_k, w_k) float32 for k in stages]."""
        with autocast(self.amp, self.device):
            return [f.float() for f in self.backbone(x)]

    @torch.inference_mode()
    def embed(self, clips_uint8, context: str = "clip") -> list[torch.Tensor]:
        """Context selection + preprocess + forward: the path both the cache and live use take."""
        x = preprocess(context_clip(clips_uint8, context, self.t0_patch), self.mean, self.std, self.device)
        return self(x)

    def feature_shapes(self, frames: int, size, context: str = "clip") -> list[tuple[int, int, int]]:
        """[(C, h, w)] per stage for clips of `frames` x size (H, W), by one zero forward."""
        dummy = np.zeros((1, frames, int(size[0]), int(size[1]), 3), np.uint8)
        shapes = [tuple(int(d) for d in f.shape[1:]) for f in self.embed(dummy, context)]
        self.info["feature_shapes"] = {f"stage{s}": list(sh) for s, sh in zip(self.stages, shapes)}
        return shapes


def load_video_encoder(name: str, weights: str = "none", stages=None, seed: int = 0, device="cpu",
                       amp: str = "none") -> VideoEncoder:
    """swin3d_t | r3d_18 (torchvision; weights KINETICS400_V1, fetched into the torch hub cache
    unless offline, a state-dict file, or none = seeded random init) | efficientnet_lite0/1/2
    (timm; weights imagenet from the PyPI wheel, a state-dict file, or none) | pixels; returning
    `stages` (default: all). amp: auto | bf16 | fp16 | none (io.amp.resolve_amp); info["amp"]
    is the dtype used, info["amp_requested"] what was asked."""
    import torchvision

    spec = vision_spec(name)  # ValueError listing the table for an unknown name
    if spec.strides is None and stages is None:
        raise ValueError(f"{name}: name the stages (a timm- or hf- model's are its own)")
    stages = sorted(int(s) for s in (spec.strides if stages is None else stages))
    bad = [s for s in stages if spec.strides is not None and s not in spec.strides]
    if bad or not stages:
        raise ValueError(f"{name}: stages {stages} not available; choose from {list(spec.strides or [])}")
    backbone, info, (mean, std), total = _builder(spec.module)(name, weights, stages, seed)
    info.update({"torchvision": torchvision.__version__, "torch": torch.__version__, "seed": int(seed),
                 "params_full": total})
    info.setdefault("revision", f"torchvision {torchvision.__version__}")  # what embed's store attrs say
    enc = VideoEncoder(backbone, name, stages, amp, device, info, mean, std)
    log.info("video encoder %s: weights %s (%s); %s parameters used of %s; stages %s",
             name, info["weights"], info["weights_sha256"][:24], f"{enc.info['params']:,}", f"{total:,}", stages)
    return enc


def check_weights(name: str, weights: str) -> None:
    """Where encoder `name`'s hub weights must be fetched and may not (offline, not cached), one
    line (EncoderWeightsMissing) naming the fetch command: the embed stage asks before it reads
    or embeds anything."""
    entry = vision_entry(name)
    if entry == "hf-":
        from affordtissue.encoders.hf import resolve

        resolve(name, weights, f"vision_encoder.weights.{name}")
    elif entry == "timm-":
        from affordtissue.constants import hub_model
        from affordtissue.encoders.timmnet import fetch_weights, is_hub

        if is_hub(weights):
            fetch_weights(hub_model(name), weights)


def _builder(module: str):
    """The `build(name, weights, stages, seed)` of the encoders/ module the table names."""
    if module == "torchvideo":
        from affordtissue.encoders.torchvideo import build
    elif module == "frame":
        from affordtissue.encoders.frame import build
    elif module == "pixels":
        from affordtissue.encoders.pixels import build
    elif module == "timm":
        from affordtissue.encoders.timmnet import build
    elif module == "hf":
        from affordtissue.encoders.hf import build
    else:
        raise ValueError(f"encoder table names module {module!r}, which encoders/ does not have")
    return build
