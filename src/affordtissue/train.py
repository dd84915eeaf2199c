"""Train only the decoder, on the cached embeddings (the paper's recipe, docs/design.md section 1).

The whole cache is loaded into memory once, as float32 (it is small: the default's swin3d_t store
is 1,248 x 112,896 values, 0.56 GB), so the training loop neither touches the disk nor converts
the stored float16 every step.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from safetensors import safe_open

from . import __version__
from .config import (LossConfig, ModelConfig, TrainConfig, load_params, resolve_device, section)
from .models import build_decoder, count_parameters, heatmap_loss
from .samples import SampleIndex, load_index

log = logging.getLogger(__name__)


@dataclass
class CachedData:
    """Everything the decoder trains and scores on, in memory."""

    index: SampleIndex
    feats: list            # [(N, C_k, h_k, w_k) float32 tensor], finest first
    text_table: torch.Tensor  # (P, D) float32, one row per prompt
    text_rows: np.ndarray  # (N,) prompt row of each sample
    heatmaps: torch.Tensor # (N, h, w) float32 targets at the decoder's output size
    video_attrs: dict
    text_attrs: dict

    @property
    def feat_channels(self) -> list[int]:
        return [int(f.shape[1]) for f in self.feats]

    @property
    def feat_grids(self) -> list[list[int]]:
        return [[int(v) for v in f.shape[-2:]] for f in self.feats]

    def batch(self, rows, device):
        rows_t = torch.as_tensor(rows, dtype=torch.long)
        feats = [f[rows_t].to(device, torch.float32) for f in self.feats]
        text = self.text_table[torch.as_tensor(self.text_rows[rows], dtype=torch.long)].to(device)
        return feats, text, self.heatmaps[rows_t].to(device)


def store_path(root: str | Path, kind: str, name: str, context: str | None = None) -> Path:
    """Where the embed stages write a store: text_<name>.zarr, video_<name>_<context>.zarr."""
    root = Path(root)
    return root / (f"text_{name}.zarr" if kind == "text" else f"video_{name}_{context}.zarr")


def load_cached(samples_path, text_store, video_store, prompt_drop, vision: dict | None = None,
                text_encoder: str | None = None, targets=None) -> CachedData:
    """Load the decoded index (targets made with `targets`), the video features and the text
    table; refuse stale stores."""
    from .encoders.text import prompt_row
    from .stores import open_text_store, open_video_store

    index = load_index(samples_path, targets)
    expect_video = {"fingerprint": index.attrs["fingerprint"], **(vision or {})}
    feats, vattrs = open_video_store(video_store, expect_video)
    expect_text = {"encoder": text_encoder} if text_encoder else {}
    table, tattrs = open_text_store(text_store, expect_text)
    drop = tuple(prompt_drop)
    rows = np.array([prompt_row(int(p), drop) for p in index.columns["pair"]], dtype=np.int64)
    log.info("cache: %d samples; video %s %s; text %s %s", len(index), vattrs.get("encoder"),
             [tuple(f.shape[1:]) for f in feats], tattrs.get("encoder"), tuple(table.shape))
    return CachedData(
        index=index, feats=[torch.from_numpy(np.asarray(f, np.float32)) for f in feats],
        text_table=torch.from_numpy(np.asarray(table, np.float32)), text_rows=rows,
        heatmaps=torch.from_numpy(index.heatmaps), video_attrs=vattrs, text_attrs=tattrs,
    )


def cosine_lr(step: int, total: int, warmup: int) -> float:
    """Linear warm-up then cosine decay to zero, as a multiplier of the base lr."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


@torch.inference_mode()
def predict_logits(model, data: CachedData, rows, device, batch_size: int = 64) -> torch.Tensor:
    """(n, h, w) float32 logits for the given sample rows, on the CPU."""
    model.eval()
    out = []
    for i in range(0, len(rows), batch_size):
        feats, text, _ = data.batch(rows[i:i + batch_size], device)
        out.append(model(feats, text).float().cpu())
    return torch.cat(out) if out else torch.zeros(0)


def quick_metrics(logits: torch.Tensor, data: CachedData, rows) -> dict:
    """Cheap validation metrics at the decoder's resolution: loss parts, soft Dice, PCK."""
    target = data.heatmaps[torch.as_tensor(rows, dtype=torch.long)]
    p = torch.sigmoid(logits)
    dice = (2 * (p * target).flatten(1).sum(1) / (p.flatten(1).sum(1) + target.flatten(1).sum(1) + 1e-6)).mean()
    n, h, w = logits.shape
    flat = logits.flatten(1).argmax(1)
    iy, ix = (flat // w).numpy(), (flat % w).numpy()
    size = data.index.frame_size[rows].astype(np.float64)  # (n, 2) H, W
    px = (ix + 0.5) * size[:, 1] / w
    py = (iy + 0.5) * size[:, 0] / h
    c = data.index.centroids[rows]
    dist = np.hypot(px - c[:, 0], py - c[:, 1]) / size.max(1)
    return {"dice": float(dice), "pck@0.05": float((dist <= 0.05).mean()), "pck@0.1": float((dist <= 0.1).mean())}


def train_rows(index: SampleIndex, use_views: bool) -> np.ndarray:
    return index.select("train", views=use_views)


def selection_score(rec: dict, select_metric: str) -> float:
    """How an epoch's record ranks for keeping its weights (higher is better; ties go later).

    `last`: the final epoch (the cosine schedule ends at lr 0); `loss`: lowest validation loss;
    otherwise the validation metric of that name (train loss when there is no validation split).
    """
    if select_metric == "last":
        return float(rec["epoch"])
    if select_metric == "loss" and "val_loss" in rec:
        return -rec["val_loss"]
    return rec.get(f"val_{select_metric}", -rec["train_loss"])


def train_decoder(data: CachedData, decoder: str, model_cfg: ModelConfig, loss_cfg: LossConfig,
                  train_cfg: TrainConfig, device, live=None, seed: int | None = None):
    """Train a decoder; returns (best model, model args, history list of per-epoch dicts)."""
    seed = train_cfg.seed if seed is None else seed
    torch.manual_seed(seed)
    rows_tr = train_rows(data.index, train_cfg.use_views)
    rows_va = data.index.select("val", views=False)
    if len(rows_tr) == 0:
        raise ValueError(f"{data.index.path}: no training samples")
    model_args = dict(decoder=decoder, feat_channels=data.feat_channels, feat_grids=data.feat_grids,
                      text_dim=int(data.text_table.shape[1]), **asdict(model_cfg))
    grid = tuple(data.feat_grids[-1 if model_cfg.tokens == "coarse" else 0])
    out_size = (grid[0] * model_cfg.patch, grid[1] * model_cfg.patch)
    if tuple(data.heatmaps.shape[1:]) != out_size:
        raise ValueError(
            f"{data.index.path}: targets.size {tuple(data.heatmaps.shape[1:])} does not match the decoder output "
            f"{out_size} (feature grid {grid} x model.patch {model_cfg.patch}); set targets.size to {list(out_size)}")
    model = build_decoder(**model_args).to(device)
    model.text.set_prompt_stats(data.text_table[np.unique(data.text_rows[rows_tr])])
    log.info("decoder %s: %d trainable parameters; %d train samples (views %s), %d val",
             decoder, count_parameters(model), len(rows_tr), train_cfg.use_views, len(rows_va))
    opt = torch.optim.AdamW(model.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    steps_per_epoch = math.ceil(len(rows_tr) / train_cfg.batch_size)
    total = steps_per_epoch * train_cfg.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: cosine_lr(s, total, train_cfg.warmup_epochs * steps_per_epoch))
    gen = torch.Generator().manual_seed(seed)
    best_score, best_state, history = -math.inf, None, []
    for epoch in range(train_cfg.epochs):
        model.train()
        t0 = time.perf_counter()
        perm = rows_tr[torch.randperm(len(rows_tr), generator=gen).numpy()]
        losses = []
        for i in range(0, len(perm), train_cfg.batch_size):
            feats, text, target = data.batch(perm[i:i + train_cfg.batch_size], device)
            loss = heatmap_loss(model(feats, text), target, loss_cfg.bce, loss_cfg.soft_iou)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
        rec = {"epoch": epoch, "train_loss": float(np.mean(losses)), "lr": opt.param_groups[0]["lr"],
               "epoch_s": time.perf_counter() - t0}
        if len(rows_va):
            logits = predict_logits(model, data, rows_va, device)
            target = data.heatmaps[torch.as_tensor(rows_va, dtype=torch.long)]
            rec["val_loss"] = float(heatmap_loss(logits, target, loss_cfg.bce, loss_cfg.soft_iou))
            rec.update({f"val_{k}": v for k, v in quick_metrics(logits, data, rows_va).items()})
        score = selection_score(rec, train_cfg.select_metric)
        # Ties (PCK is coarse on small val sets) go to the later epoch: lower loss, same hits.
        if score >= best_score:
            best_score, rec["best"] = score, True
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        history.append(rec)
        if live is not None:
            for k, v in rec.items():
                if k not in ("epoch", "best"):
                    live.log_metric(k if k.startswith("val_") else f"train/{k}" if k != "lr" else "lr", v)
            live.next_step()
        log.debug("epoch %d %s", epoch, {k: round(v, 4) if isinstance(v, float) else v for k, v in rec.items()})
    model.load_state_dict(best_state)
    model.eval()
    return model, model_args, history


def save_checkpoint(path, model, model_args: dict, meta: dict) -> None:
    """Weights as safetensors; model arguments and provenance in its metadata (atomically)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(tmp), metadata={"model_args": json.dumps(model_args),
                                         "meta": json.dumps(meta), "code_version": __version__})
    os.replace(tmp, path)


def load_checkpoint(path, device="cpu"):
    """Rebuild a decoder from a checkpoint alone: (model in eval mode, model_args, meta)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    with safe_open(str(path), framework="pt") as f:
        md = f.metadata() or {}
    if "model_args" not in md:
        raise ValueError(f"{path}: not an AffordTissue checkpoint (no model_args metadata)")
    model_args, meta = json.loads(md["model_args"]), json.loads(md.get("meta", "{}"))
    model = build_decoder(**model_args)
    model.load_state_dict(load_file(str(path)))
    return model.to(device).eval(), model_args, meta


def checkpoint_meta(data: CachedData, prompt_drop, history, train_cfg: TrainConfig) -> dict:
    """Provenance a checkpoint carries: which caches, encoders, clip and prompt it was trained on."""
    best = next((h for h in reversed(history) if h.get("best")), history[-1])
    return {
        "video_store": data.video_attrs, "text_store": data.text_attrs,
        "prompt_drop": list(prompt_drop),
        "samples": {**data.index.attrs.get("params", {}), "targets": data.index.attrs.get("targets")},
        "samples_fingerprint": data.index.attrs.get("fingerprint"),
        "best_epoch": best["epoch"], "best": {k: v for k, v in best.items() if k.startswith("val_")},
        "train": asdict(train_cfg),
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--samples", default="data/decoded/samples.h5")
    p.add_argument("--stores", default="data/embeddings", help="folder of the embedding stores")
    p.add_argument("--out", default="models/full/model.safetensors")
    p.add_argument("--live", default="dvclive/train", help="DVCLive folder ('' for none)")


def run(args) -> int:
    params = load_params(args.params)
    t_cfg, v_cfg = section(params, "text_encoder"), section(params, "vision_encoder")
    prompt, train_cfg = section(params, "prompt"), section(params, "train")
    device = resolve_device(params.get("device", "auto"))
    data = load_cached(
        args.samples, store_path(args.stores, "text", t_cfg.name),
        store_path(args.stores, "video", v_cfg.name, v_cfg.context), prompt.drop,
        vision={"encoder": v_cfg.name, "context": v_cfg.context}, text_encoder=t_cfg.name,
        targets=section(params, "targets"),
    )
    live = None
    if args.live:
        from dvclive import Live
        live = Live(args.live, report=None, save_dvc_exp=False)
    t0 = time.perf_counter()
    model, model_args, history = train_decoder(
        data, params.get("decoder", "adaln"), section(params, "model"), section(params, "loss"),
        train_cfg, device, live=live)
    log.info("trained in %.1f s (%d epochs)", time.perf_counter() - t0, len(history))
    if live is not None:
        live.end()
    save_checkpoint(args.out, model, model_args, checkpoint_meta(data, prompt.drop, history, train_cfg))
    log.info("checkpoint: %s", args.out)
    return 0
