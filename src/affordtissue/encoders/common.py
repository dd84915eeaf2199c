"""What every vision encoder shares: the input preprocessing, the context frames, time pooling,
reading a state-dict file and hashing a module's weights."""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

# Kinetics-400 statistics of torchvision's video classification models (r3d_18's transforms).
KINETICS_MEAN = (0.43216, 0.394666, 0.37645)
KINETICS_STD = (0.22803, 0.22145, 0.216989)
MIN_FRAMES = 2  # the encoders' smallest temporal input (swin3d_t's patch is 2 frames deep)
CONTEXTS = ("clip", "frame")


def preprocess(clips, mean=KINETICS_MEAN, std=KINETICS_STD, device=None) -> torch.Tensor:
    """(B, T, H, W, 3) uint8 RGB -> (B, 3, T, H, W) float32, /255 then mean/std normalised.

    The one preprocessing of the embed stage and the live predictor (via VideoEncoder.embed).
    """
    x = torch.as_tensor(clips)
    if x.ndim != 5 or x.shape[-1] != 3 or x.dtype != torch.uint8:
        raise ValueError(f"clips must be (B, T, H, W, 3) uint8 RGB, got {tuple(x.shape)} {x.dtype}")
    x = x.to(device).permute(0, 4, 1, 2, 3).float().div_(255.0)           # (B, 3, T, H, W)
    m = torch.tensor(mean, device=x.device).view(1, 3, 1, 1, 1)
    s = torch.tensor(std, device=x.device).view(1, 3, 1, 1, 1)
    return ((x - m) / s).contiguous()


def _repeat_last(clips, k: int):
    last = clips[:, -1:]
    if isinstance(last, torch.Tensor):
        return last.expand(-1, k, *last.shape[2:]).contiguous()
    return np.repeat(last, k, axis=1)


def context_clip(clips, context: str, t0_patch: int = 1):
    """The frames the encoder sees. Works on (B, T, H, W, 3) arrays or tensors.

    `frame`: the target (last) frame alone, repeated to MIN_FRAMES (the w/o-previous-frames
    ablation). `clip`: the context frames; with `t0_patch` k > 1 (the encoder's temporal patch
    depth) the oldest k-1 frames make way for k-1 more copies of the target frame, so the target
    frame fills the last temporal patch alone instead of sharing it with the frame before it.
    """
    if context == "frame":
        return _repeat_last(clips, MIN_FRAMES)
    if context != "clip":
        raise ValueError(f"context {context!r}; choose one of {list(CONTEXTS)}")
    k = int(t0_patch)
    if k <= 1 or clips.shape[1] <= k:
        return clips
    rest = clips[:, k - 1:]
    tail = _repeat_last(clips, k - 1)
    return torch.cat([rest, tail], 1) if isinstance(rest, torch.Tensor) else np.concatenate([rest, tail], 1)


def pool_time(x: torch.Tensor) -> torch.Tensor:
    """(B, C, T, h, w) -> (B, 2C, h, w): the mean over time, then the last time step (t0).

    A mean alone smears the target frame's layout over the camera's motion across the context;
    the last step keeps it aligned with t0 while the mean carries the past (occluded targets,
    tool motion); docs/training.md measures both against the mean alone.
    """
    return torch.cat([x.mean(2), x[:, :, -1]], dim=1)


def read_state_dict(path: Path) -> dict:
    """A state dict from a .safetensors or torch file, unwrapped from common checkpoint wrappers."""
    import pickle

    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd = load_file(str(path))
        else:
            # weights_only refuses pickled objects other than tensors and plain containers; its
            # warning about the pickle protocol would print above the one-line error below
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
                sd = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise ValueError(f"{path}: a pickled object, not a state dict of tensors (save one with "
                         f"torch.save(model.state_dict(), path))") from None
    except (RuntimeError, ValueError, EOFError, OSError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"{path}: not a state dict of tensors ({first})") from None
    for key in ("state_dict", "model"):  # common checkpoint wrappers
        if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
            sd = sd[key]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise ValueError(f"{path}: holds a {type(sd).__name__}, not a state dict of tensors")
    bad = [k for k, v in sd.items() if v.is_floating_point() and not bool(v.isfinite().all())]
    if bad:
        raise ValueError(f"{path}: weights are not finite: {bad[0]} has {int((~sd[bad[0]].isfinite()).sum())} "
                         f"NaN/inf values" + (f" (and {len(bad) - 1} more tensors)" if len(bad) > 1 else ""))
    return {k.removeprefix("module."): v for k, v in sd.items()}


def state_sha256(module: nn.Module) -> str:
    """sha256 over a module's state dict (names, shapes, bytes): identifies a random init too."""
    h = hashlib.sha256()
    for k, v in sorted(module.state_dict().items()):
        v = v.detach().cpu().contiguous()
        h.update(k.encode() + str(tuple(v.shape)).encode() + str(v.dtype).encode())
        h.update(v.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()

