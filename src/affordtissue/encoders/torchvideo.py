"""torchvision's video networks as frozen multi-scale encoders: swin3d_t (paper) and r3d_18.

The paper (section 3) runs a frozen Video Swin Transformer over the target frame and its past
frames and hands (B, C, H, W) features to the decoder; the ablation swaps in a 3D ResNet-18.
Both come from torchvision (`torchvision/models/video/{swin_transformer,resnet}.py`); we keep
the intermediate stages (time pooled by `common.pool_time`: mean and last step) because dense
prediction wants the finer grids. Weights: KINETICS400_V1 (fetched into the torch hub cache
unless offline), a state-dict file, or none (seeded random init).
"""

from __future__ import annotations

import logging
import types
from pathlib import Path
from urllib.parse import urlparse

import torch
import torch.nn as nn
import torch.nn.functional as F

from affordtissue.encoders.common import (
    KINETICS_MEAN,
    KINETICS_STD,
    pool_time,
    read_state_dict,
    state_sha256,
)
from affordtissue.encoders.weights import (
    FETCH_COMMAND,
    EncoderWeightsMissing,
    file_sha256,
    offline,
    offline_reason,
)

log = logging.getLogger(__name__)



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


def _torchvision(name):
    from torchvision.models.video import (
        R3D_18_Weights,
        Swin3D_T_Weights,
        r3d_18,
        swin3d_t,
    )

    return {"swin3d_t": (swin3d_t, Swin3D_T_Weights), "r3d_18": (r3d_18, R3D_18_Weights)}[name]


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

    Offline (encoders.weights.offline()) a missing file raises EncoderWeightsMissing; a cached file is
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



def build(name: str, weights: str, stages, seed: int):
    """(backbone returning `stages`, weights info, (mean, std), parameters of the full network)."""
    net, info, norm = build_torchvision(name, weights, seed)
    info["state_sha256"] = state_sha256(net)
    backbone = (SwinStages if name == "swin3d_t" else ResNetStages)(net, stages)
    return backbone, info, norm, sum(p.numel() for p in net.parameters())
