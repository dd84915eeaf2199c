"""timm image backbones by name: `timm-<architecture>` is any model of timm's registry, run on
every context frame and time pooled as EfficientNet-Lite is (`common.pool_time`).

The stages are timm's feature extraction: `feature_info` names the network's feature maps with
their reduction (stride); stage k is the deepest map of stride 2^(k+1) (a patch-14 ViT's 14
counts as 16), taken by `forward_intermediates` with the layers after the last wanted one pruned.
ViTs (and other models with `dynamic_img_size`) take any input size: their patch tokens, the
prefix tokens dropped and the final norm applied, come back as a (C, h, w) grid. A map whose grid
is not ceil(px / stride) (patch 14) is resized bilinearly to it; the store's `native_strides` and
`preprocessing` say so.

Weights: none (seeded random init), a state-dict file in timm's key names (a classifier-less one
too), `hub` / `hub:<tag>`: timm's pretrained weights from the Hugging Face hub (timm/<arch>.<tag>),
or `hf://<org>/<repo>/<file>@<revision>`: a checkpoint file of any hub repository for this
architecture (a surgical backbone's), both fetched into the Hugging Face cache unless offline and
loaded through timm's pretrained path (the architecture's checkpoint filter: MAE-style keys, a
position table of another size); the store records the file's sha256 and the commit it came from.
Mean and std are the architecture's pretrained_cfg.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from affordtissue.constants import feature_grid, hf_cache_dir, hub_model, stage_of_stride
from affordtissue.encoders.common import pool_time, read_state_dict, state_sha256
from affordtissue.encoders.weights import (
    FETCH_COMMAND,
    EncoderWeightsMissing,
    file_sha256,
    offline,
    offline_reason,
)

log = logging.getLogger(__name__)


def is_hub(weights: str) -> bool:
    """Whether timm weights are fetched: hub, hub:<tag>, hf://..."""
    return weights == "hub" or weights.startswith(("hub:", "hf://"))


def _vit_like(arch: str) -> bool:
    """Whether timm builds `arch` with a patch grid of any size (ViT, EVA, DeiT...)."""
    import timm

    with torch.device("meta"):
        probe = timm.create_model(arch, pretrained=False)
    return hasattr(probe, "dynamic_img_size")


def hub_file(weights: str) -> tuple[str, str, str | None]:
    """(repo id, file, revision) of `hf://<org>/<repo>/<file>@<revision>`."""
    rest, _, rev = weights[len("hf://"):].partition("@")
    parts = rest.split("/")
    if len(parts) < 3 or not all(parts):
        raise ValueError(f"{weights!r}: expected hf://<org>/<repo>/<file>@<revision>")
    return "/".join(parts[:2]), "/".join(parts[2:]), rev or None


def _download(repo: str, files, revision: str | None, what: str) -> Path:
    from huggingface_hub import hf_hub_download

    cache, err = hf_cache_dir(), None
    for filename in files:
        try:
            return Path(hf_hub_download(repo, filename, revision=revision, cache_dir=cache,
                                        local_files_only=offline()))
        except Exception as e:  # LocalEntryNotFoundError, EntryNotFoundError, connection errors
            err = e
    how = (f"{offline_reason()}: on a connected machine run `{FETCH_COMMAND}`, then copy {cache} here"
           if offline() else "the download failed (set AFFORDTISSUE_OFFLINE=1 on machines without a connection)")
    raise EncoderWeightsMissing(f"{what} weights: {repo} ({', '.join(files)} at {revision or 'main'}) is not in the "
                                f"Hugging Face cache {cache} and {how} ({type(err).__name__})")


def fetch_timm(arch: str, tag: str | None) -> tuple[Path, str, str]:
    """(weights file, commit, hub id) of timm's pretrained `arch`.`tag` in the Hugging Face cache,
    downloaded there unless offline (EncoderWeightsMissing naming FETCH_COMMAND otherwise)."""
    import timm
    full = f"{arch}.{tag}" if tag else arch
    try:
        with torch.device("meta"):
            cfg = timm.create_model(full, pretrained=False).pretrained_cfg
    except RuntimeError as e:  # an unknown pretrained tag
        raise ValueError(f"timm {full}: {str(e).splitlines()[0]} (timm.list_pretrained('{arch}*') lists the tags)") from None
    hub_id = cfg.get("hf_hub_id")
    if not hub_id:
        raise EncoderWeightsMissing(f"timm {full}: its pretrained weights are not on the Hugging Face hub "
                                    f"(pretrained_cfg has no hf_hub_id); give a state-dict file instead")
    path = _download(hub_id, ("model.safetensors", "pytorch_model.bin"), None, f"timm {full}")
    return path, path.parent.name, hub_id


def fetch_weights(arch: str, weights: str) -> tuple[Path, str, str]:
    """(file, commit, hub id) of timm weights hub | hub:<tag> | hf://<org>/<repo>/<file>@<revision>."""
    if weights.startswith("hf://"):
        repo, filename, rev = hub_file(weights)
        path = _download(repo, (filename,), rev, f"timm {arch}")
        return path, path.parent.name if path.parent.parent.name == "snapshots" else rev, repo
    return fetch_timm(arch, weights.split(":", 1)[1] if ":" in weights else None)


def load_timm_state(net: nn.Module, sd: dict, where: str) -> None:
    """`sd` into `net` by name; the classifier may be missing (a backbone-only file), nothing else."""
    head = tuple(f"{c}." for c in ([net.pretrained_cfg.get("classifier")] if isinstance(
        net.pretrained_cfg.get("classifier"), str) else net.pretrained_cfg.get("classifier") or ()))
    missing, unexpected = net.load_state_dict(sd, strict=False)
    bad = [k for k in missing if not k.startswith(head)]
    if bad or unexpected:
        raise ValueError(f"{where}: state dict does not fit timm {type(net).__name__}: {len(bad)} missing "
                         f"(e.g. {bad[:3]}), {len(unexpected)} unexpected (e.g. {list(unexpected)[:3]}); "
                         f"save it with torch.save(timm_model.state_dict(), path)")


def build_timm(name: str, weights: str, seed: int):
    """(timm model, weights info, (mean, std)) for weights none | hub | hub:<tag> | a state-dict file."""
    import timm

    arch = hub_model(name)
    if not timm.is_model(arch):
        raise ValueError(f"{name}: timm has no architecture {arch!r} (timm.list_models() lists them)")
    kw = {"dynamic_img_size": True, "dynamic_img_pad": True} if _vit_like(arch) else {}
    info = {"hub_id": arch, "timm": timm.__version__}
    with torch.random.fork_rng(devices=[]):  # seeded init that leaves the caller's RNG alone
        torch.manual_seed(seed)
        if weights == "none":
            net = timm.create_model(arch, pretrained=False, **kw)
            info.update(weights="none", weights_sha256=f"random-init seed {seed}", hub_revision="random init")
        elif is_hub(weights):
            tag = weights.split(":", 1)[1] if weights.startswith("hub:") else None
            path, commit, hub_id = fetch_weights(arch, weights)
            net = timm.create_model(f"{arch}.{tag}" if tag else arch, pretrained=True,
                                    pretrained_cfg_overlay={"file": str(path), "source": "file"}, **kw)
            info.update(weights=weights, weights_file=str(path), weights_sha256=file_sha256(path),
                        hub_id=hub_id, hub_revision=commit)
        else:
            path = Path(weights)
            if not path.is_file():
                raise EncoderWeightsMissing(f"vision_encoder.weights.{name} = {weights!r} is neither hub, "
                                            f"hub:<tag>, an existing state-dict file, nor none")
            net = timm.create_model(arch, pretrained=False, **kw)
            load_timm_state(net, read_state_dict(path), str(path))
            info.update(weights=str(weights), weights_file=str(path), weights_sha256=file_sha256(path),
                        hub_revision="local file")
    info["revision"] = f"{info['hub_id']} @ {info['hub_revision']}"
    cfg = net.pretrained_cfg
    return net.eval(), info, (tuple(cfg.get("mean", (0.485, 0.456, 0.406))), tuple(cfg.get("std", (0.229, 0.224, 0.225))))


class TimmStages(nn.Module):
    """A timm model run frame by frame through `forward_intermediates` up to the last wanted
    stage; each stage's (B*T, C, h, w) map, resized to the stride's grid where it differs, is
    pooled over the clip's T frames: (B, 2C, h, w)."""

    def __init__(self, net: nn.Module, name: str, stages):
        super().__init__()
        self.name, self.stages = name, list(stages)
        index = {}
        for i, f in enumerate(net.feature_info):  # the deepest map of each stride
            index[stage_of_stride(f["reduction"])] = (i, f["reduction"])
        bad = [s for s in self.stages if s not in index]
        if bad:
            raise ValueError(f"{name}: stages {bad} not available; choose from {sorted(index)}")
        self.indices = [index[s][0] for s in self.stages]
        self.native = {s: index[s][1] for s in self.stages}
        self.vit = hasattr(net, "dynamic_img_size")
        net.prune_intermediate_layers(self.indices, prune_norm=not self.vit, prune_head=True)
        self.net = net

    def forward(self, x):
        b, c, t, h, w = x.shape
        kw = {"norm": True} if self.vit else {}
        feats = self.net.forward_intermediates(x.permute(0, 2, 1, 3, 4).reshape(b * t, c, h, w),
                                               indices=self.indices, intermediates_only=True, **kw)
        out = []
        for s, f in zip(self.stages, feats):                               # (B*T, C, h, w)
            grid = feature_grid(self.name, s, (h, w))
            f = f.float()
            if tuple(f.shape[-2:]) != grid:
                f = F.interpolate(f, size=grid, mode="bilinear", align_corners=False)
            out.append(pool_time(f.view(b, t, *f.shape[1:]).transpose(1, 2)))  # (B, 2C, h, w)
        return out


def build(name: str, weights: str, stages, seed: int):
    """(backbone returning `stages`, weights info, (mean, std), parameters of the full network)."""
    net, info, norm = build_timm(name, weights, seed)
    info["state_sha256"] = state_sha256(net)
    total = sum(p.numel() for p in net.parameters())
    backbone = TimmStages(net, name, stages)
    info["native_strides"] = {f"stage{s}": int(r) for s, r in backbone.native.items()}
    resized = [s for s, r in backbone.native.items() if r != 2 ** (s + 1)]
    info["input"] = ("every context frame at clip.px" + (
        f"; stage {resized} maps (native stride {[backbone.native[s] for s in resized]}) resized bilinearly to "
        f"the ceil(px / stride) grid" if resized else ""))
    return backbone, info, norm, total
