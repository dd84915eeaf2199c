"""Frozen vision encoders returning multi-scale feature maps: swin3d_t (paper), r3d_18,
efficientnet_lite0/1/2 (per frame, ImageNet weights: encoders/frame.py), pixels.

The paper (section 3) runs a frozen Video Swin Transformer over the target frame and its past
frames and hands (B, C, H, W) features to the decoder; the ablation swaps in a 3D ResNet-18.
Both come from torchvision (`torchvision/models/video/{swin_transformer,resnet}.py`); we keep
the intermediate stages (time pooled by `pool_time`: mean and last step) because dense
prediction wants the finer grids.
`pixels` is a control with no learned features: the frames themselves, area-downsampled.
"""

from __future__ import annotations

import hashlib
import logging
import types
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from affordtissue.constants import VISION_ENCODERS, VISION_STAGES, VISION_STRIDES
from affordtissue.encoders import (
    FETCH_COMMAND,
    EncoderWeightsMissing,
    autocast,
    file_sha256,
    frame,
    offline,
    offline_reason,
    resolve_amp,
)

log = logging.getLogger(__name__)

# Kinetics-400 statistics of torchvision's video classification models (r3d_18's transforms).
KINETICS_MEAN = (0.43216, 0.394666, 0.37645)
KINETICS_STD = (0.22803, 0.22145, 0.216989)
MIN_FRAMES = 2  # the encoders' smallest temporal input (swin3d_t's patch is 2 frames deep)
CONTEXTS = ("clip", "frame")

# Stage numbers each encoder can return, finest first, and their spatial stride.
STAGES, STRIDES = VISION_STAGES, VISION_STRIDES
assert tuple(STAGES) == VISION_ENCODERS
assert all(STRIDES[name] == frame.STRIDES and STAGES[name] == frame.STAGES for name in frame.LITE)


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


# Frames per temporal patch: swin3d_t embeds frames in pairs; the others take frames one by one.
TEMPORAL_PATCH = {"swin3d_t": 2}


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


def window_attention_sdpa(self, x: torch.Tensor) -> torch.Tensor:
    """Inference-only ShiftedWindowAttention3d.forward: torchvision's shifted_window_attention_3d
    (torchvision/models/video/swin_transformer.py) with the relative-position bias and the shift
    mask precomputed once per input geometry and the attention fused by scaled_dot_product_attention.

    The encoder is frozen, so the bias never changes; on this CPU the fused kernel halves the bf16
    time of swin3d_t (benchmarks/bench_encoders.py). x: (B, T, H, W, C) -> (B, T, H, W, C).
    """
    from torchvision.models.video import swin_transformer as tvs

    b, t, h, w, c = x.shape
    ws, ss = tvs._get_window_and_shift_size(self.shift_size.copy(), [t, h, w], self.window_size.copy())
    pad = tvs._compute_pad_size_3d((t, h, w), tuple(ws))
    x = F.pad(x, (0, 0, 0, pad[2], 0, pad[1], 0, pad[0]))
    _, tp, hp, wp, _ = x.shape
    shifted = sum(ss) > 0
    if shifted:
        x = torch.roll(x, shifts=(-ss[0], -ss[1], -ss[2]), dims=(1, 2, 3))
    nt, nh, nw = tp // ws[0], hp // ws[1], wp // ws[2]
    n_win, n_tok, heads = nt * nh * nw, ws[0] * ws[1] * ws[2], self.num_heads
    x = x.view(b, nt, ws[0], nh, ws[1], nw, ws[2], c).permute(0, 1, 3, 5, 2, 4, 6, 7)
    x = x.reshape(b * n_win, n_tok, c)                                   # (B*nW, N, C)
    autocast = x.device.type in ("cpu", "cuda") and torch.is_autocast_enabled(x.device.type)
    dtype = torch.get_autocast_dtype(x.device.type) if autocast else x.dtype
    key = (tuple(ws), tuple(ss), (tp, hp, wp), dtype, x.device)
    cache = self.__dict__.setdefault("_sdpa_masks", {})
    if key not in cache:  # (g, heads, N, N) additive mask, g = nW for shifted windows else 1
        mask = self.get_relative_position_bias(ws)[0].unsqueeze(0)        # (1, heads, N, N)
        if shifted:
            shift = tvs._compute_attention_mask_3d(x, (tp, hp, wp), tuple(ws), tuple(ss))  # (nW, N, N)
            mask = mask + shift.unsqueeze(1)
        cache[key] = mask.to(dtype).contiguous()
    mask = cache[key]
    g = mask.shape[0]
    qkv = F.linear(x, self.qkv.weight, self.qkv.bias)                    # (B*nW, N, 3C)
    qkv = qkv.reshape(b * n_win // g, g, n_tok, 3, heads, c // heads).permute(3, 0, 1, 4, 2, 5)
    q, k, v = (y.reshape(b * n_win // g, g * heads, n_tok, c // heads) for y in qkv)
    o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask.view(1, g * heads, n_tok, n_tok).to(q.dtype))
    x = o.view(b * n_win, heads, n_tok, c // heads).transpose(1, 2).reshape(b * n_win, n_tok, c)
    x = F.linear(x, self.proj.weight, self.proj.bias)                    # (B*nW, N, C)
    x = x.view(b, nt, nh, nw, ws[0], ws[1], ws[2], c).permute(0, 1, 4, 2, 5, 3, 6, 7).reshape(b, tp, hp, wp, c)
    if shifted:
        x = torch.roll(x, shifts=tuple(ss), dims=(1, 2, 3))
    return x[:, :t, :h, :w, :].contiguous()


def pool_time(x: torch.Tensor) -> torch.Tensor:
    """(B, C, T, h, w) -> (B, 2C, h, w): the mean over time, then the last time step (t0).

    A mean alone smears the target frame's layout over the camera's motion across the context;
    the last step keeps it aligned with t0 while the mean carries the past (occluded targets,
    tool motion); docs/training.md measures both against the mean alone.
    """
    return torch.cat([x.mean(2), x[:, :, -1]], dim=1)


class SwinStages(nn.Module):
    """torchvision swin3d_t truncated after the last wanted stage; stage k = features[2k-2].

    `fused` swaps each window attention's forward for window_attention_sdpa (same maths)."""

    BLOCK = {1: 0, 2: 2, 3: 4, 4: 6}

    def __init__(self, net, stages, fused: bool = True):
        super().__init__()
        from torchvision.models.video.swin_transformer import ShiftedWindowAttention3d

        self.stages = list(stages)
        self.patch_embed, self.pos_drop = net.patch_embed, net.pos_drop
        self.features = net.features[: max(self.BLOCK[s] for s in stages) + 1]
        self.take = {self.BLOCK[s]: s for s in stages}
        if fused:
            for m in self.features.modules():
                if isinstance(m, ShiftedWindowAttention3d):
                    m.forward = types.MethodType(window_attention_sdpa, m)

    def forward(self, x):
        x = self.pos_drop(self.patch_embed(x))                  # (B, T/2, H/4, W/4, 96)
        out = {}
        for i, block in enumerate(self.features):
            x = block(x)                                        # (B, T', h, w, C)
            if i in self.take:
                out[self.take[i]] = pool_time(x.float().permute(0, 4, 1, 2, 3))  # (B, 2C, h, w)
        return [out[s] for s in self.stages]


class ResNetStages(nn.Module):
    """torchvision r3d_18 truncated after the last wanted stage; stage k = layer{k}.

    Weights and activations are channels-last 3D: oneDNN's 3D convolutions run faster on it
    (`benchmarks/bench_encoders.py` times both layouts)."""

    def __init__(self, net, stages, memory_format=torch.channels_last_3d):
        super().__init__()
        self.stages = list(stages)
        self.stem = net.stem
        self.layers = nn.ModuleList([net.layer1, net.layer2, net.layer3, net.layer4][: max(stages)])
        self.set_memory_format(memory_format)

    def set_memory_format(self, memory_format) -> None:
        """Lay the weights, and the activations of later forwards, out in `memory_format`."""
        self.memory_format = memory_format
        self.to(memory_format=memory_format)

    def forward(self, x):
        x = self.stem(x.contiguous(memory_format=self.memory_format))  # (B, 64, T, H/2, W/2)
        out = {}
        for k, layer in enumerate(self.layers, start=1):
            x = layer(x)                                        # (B, C, T', h, w)
            out[k] = pool_time(x.float()).contiguous()          # (B, 2C, h, w)
        return [out[s] for s in self.stages]


class PixelStages(nn.Module):
    """Control: the normalised frames, frames stacked as channels, area-downsampled 8x (stage 0)
    and 16x (stage 1): the encoders' 14x14 and 7x7 grids at 112 px."""

    def __init__(self, stages):
        super().__init__()
        self.stages = list(stages)

    def forward(self, x):
        b, c, t, h, w = x.shape
        x = x.float().permute(0, 2, 1, 3, 4).reshape(b, t * c, h, w)      # (B, T*3, H, W)
        return [F.interpolate(x, size=(h // STRIDES["pixels"][s], w // STRIDES["pixels"][s]), mode="area")
                for s in self.stages]                                    # (B, T*3, H/s, W/s)


def _torchvision(name):
    from torchvision.models.video import R3D_18_Weights, Swin3D_T_Weights, r3d_18, swin3d_t

    return {"swin3d_t": (swin3d_t, Swin3D_T_Weights), "r3d_18": (r3d_18, R3D_18_Weights)}[name]


def read_state_dict(path: Path) -> dict:
    """A state dict from a .safetensors or torch file, unwrapped from common checkpoint wrappers."""
    import pickle

    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd = load_file(str(path))
        else:
            # weights_only refuses pickled objects other than tensors and plain containers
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


def torchvision_weights_path(name: str, weights: str) -> tuple[Path, str, str | None]:
    """(cache path, url, sha256 prefix from the file name) of a torchvision weights enum name.

    The cache is torchvision's own: torch.hub.get_dir()/checkpoints (TORCH_HOME/hub/checkpoints).
    """
    _, enum = _torchvision(name)
    if weights not in enum.__members__:
        raise ValueError(f"{name}: {weights!r} is not a torchvision weights name ({', '.join(enum.__members__)})")
    url = enum[weights].url
    filename = Path(urlparse(url).path).name
    m = torch.hub.HASH_REGEX.search(filename)
    return Path(torch.hub.get_dir()) / "checkpoints" / filename, url, (m.group(1) if m else None)


def _check_prefix(path: Path, prefix: str | None, what: str) -> str:
    digest = file_sha256(path)
    if prefix and not digest.startswith(prefix):
        raise ValueError(f"{path}: sha256 {digest[:16]}... does not start with {prefix}, the hash in its "
                         f"name ({what}); the file is corrupt or not the published one: delete it and "
                         f"run `{FETCH_COMMAND}` again")
    return digest


def fetch_torchvision_weights(name: str, weights: str, progress: bool = False) -> Path:
    """The hash-checked file of torchvision weights `name`/`weights` in the torch hub cache,
    downloaded there first when missing (torch.hub.download_url_to_file with the sha256 prefix
    of the file name: a file that fails the check is deleted, never left in the cache).

    Offline (encoders.offline()) a missing file raises EncoderWeightsMissing; a cached file is
    checked against its name's hash prefix either way.
    """
    path, url, prefix = torchvision_weights_path(name, weights)
    if not path.is_file():
        if offline():
            raise EncoderWeightsMissing(
                f"{name} {weights} weights missing: {path.name} is not in the torch hub cache "
                f"(looked for {path}) and {offline_reason()}. On a connected machine run "
                f"`{FETCH_COMMAND}`, then copy its {path.parent} folder (torch.hub.get_dir()/checkpoints, "
                f"moved by TORCH_HOME) to the same place here; or set vision_encoder.weights to a local "
                f"state-dict file or to none (seeded random init). Source: {url}")
        path.parent.mkdir(parents=True, exist_ok=True)
        log.info("downloading %s %s weights: %s -> %s", name, weights, url, path)
        try:
            torch.hub.download_url_to_file(url, str(path), hash_prefix=prefix, progress=progress)
        except RuntimeError as e:  # torch's "invalid hash value"; its temp file is already gone
            path.unlink(missing_ok=True)
            raise ValueError(f"{url}: downloaded file failed its hash check ({e}); nothing was "
                             f"kept in {path.parent}") from None
        except OSError as e:  # URLError, refused connections, full disks
            path.unlink(missing_ok=True)
            raise EncoderWeightsMissing(
                f"{name} {weights} weights: could not download {url} to {path} ({type(e).__name__}: {e}). "
                f"On a machine without internet set AFFORDTISSUE_OFFLINE=1 and copy the file there "
                f"(`{FETCH_COMMAND}` fetches it on a connected one)") from None
    _check_prefix(path, prefix, url)
    return path


def build_torchvision(name: str, weights: str, seed: int):
    """(full torchvision model, weights info, (mean, std)) from a weights enum name, a file, or none."""
    builder, enum = _torchvision(name)
    # Seeded init even when weights overwrite it, so building never disturbs the caller's RNG.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = builder()
    mean, std = KINETICS_MEAN, KINETICS_STD
    if weights == "none":
        return net, {"weights": "none", "weights_sha256": f"random-init seed {seed}"}, (mean, std)
    if weights in enum.__members__:
        w = enum[weights]
        path = fetch_torchvision_weights(name, weights)
        # The published transforms of these weights say which statistics they were trained with.
        t = w.transforms()
        mean, std = tuple(float(v) for v in t.mean), tuple(float(v) for v in t.std)
    else:
        path = Path(weights)
        if not path.is_file():
            raise EncoderWeightsMissing(
                f"vision_encoder.weights = {weights!r} is neither a torchvision weights name "
                f"({', '.join(enum.__members__)}) nor an existing state-dict file, nor none"
            )
    sd = read_state_dict(path)
    missing, unexpected = net.load_state_dict(sd, strict=False)
    head = ("head.", "fc.")  # the classifier is pruned: a backbone-only checkpoint is fine
    bad_missing = [k for k in missing if not k.startswith(head)]
    if bad_missing or unexpected:
        raise ValueError(
            f"{path}: state dict does not fit torchvision {name}: {len(bad_missing)} missing "
            f"(e.g. {bad_missing[:3]}), {len(unexpected)} unexpected (e.g. {list(unexpected)[:3]})"
        )
    info = {"weights": str(weights), "weights_file": str(path), "weights_sha256": file_sha256(path),
            "revision": path.name}  # torchvision's file names carry their sha256 prefix
    return net, info, (mean, std)


class VideoEncoder(nn.Module):
    """A frozen backbone returning `stages` feature maps, finest first, each (B, C, h, w) float32."""

    def __init__(self, backbone: nn.Module, name: str, stages, amp: str, device, info: dict, mean, std):
        super().__init__()
        self.amp_requested = str(amp)
        amp = resolve_amp(amp, device)  # auto -> bf16 | fp16 | none for this device
        self.backbone = backbone.to(device).eval().requires_grad_(False)
        self.name, self.stages, self.amp = name, list(stages), amp
        self.t0_patch = TEMPORAL_PATCH.get(name, 1)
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
            "t0_patch": self.t0_patch,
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
    `stages` (default: all). amp: auto | bf16 | fp16 | none (encoders.resolve_amp); info["amp"]
    is the dtype used, info["amp_requested"] what was asked."""
    import torchvision

    if name not in STAGES:
        raise ValueError(f"unknown video encoder {name!r}; choose one of {list(STAGES)}")
    stages = sorted(int(s) for s in (STAGES[name] if stages is None else stages))
    bad = [s for s in stages if s not in STAGES[name]]
    if bad or not stages:
        raise ValueError(f"{name}: stages {stages} not available; choose from {list(STAGES[name])}")
    if name == "pixels":
        backbone, total = PixelStages(stages), 0
        info = {"weights": "none (no parameters)", "weights_sha256": "none", "state_sha256": "none"}
        mean, std = KINETICS_MEAN, KINETICS_STD
    elif name in frame.LITE:
        net, info, (mean, std) = frame.build_lite(name, weights, seed)
        info["state_sha256"] = state_sha256(net)
        total = sum(p.numel() for p in net.parameters())
        backbone = frame.LiteStages(net, stages)
    else:
        net, info, (mean, std) = build_torchvision(name, weights, seed)
        info["state_sha256"] = state_sha256(net)
        total = sum(p.numel() for p in net.parameters())
        backbone = (SwinStages if name == "swin3d_t" else ResNetStages)(net, stages)
    info.update({"torchvision": torchvision.__version__, "torch": torch.__version__, "seed": int(seed),
                 "params_full": total})
    info.setdefault("revision", f"torchvision {torchvision.__version__}")  # what embed's store attrs say
    enc = VideoEncoder(backbone, name, stages, amp, device, info, mean, std)
    log.info("video encoder %s: weights %s (%s); %s parameters used of %s; stages %s",
             name, info["weights"], info["weights_sha256"][:24], f"{enc.info['params']:,}", f"{total:,}", stages)
    return enc
