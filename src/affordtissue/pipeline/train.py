"""Train only the decoder, on the cached embeddings (the paper's recipe, docs/design.md section 1).

The cache (`cache.load_cache`) is held in memory, or streamed from the store when it does not
fit `cache.memory_budget_mb` (another, shard-shuffled sample order: docs/training.md); the
checkpoint (`checkpoint`) records the caches it was trained on and the region rule of `eval`, so
every consumer draws the region the metrics scored.

DVCLive logs each epoch into a temporary folder beside `--live` (io.atomic's `.<name>.tmp-*`),
renamed into place only after the checkpoint is written: a run that stops early (a non-finite
loss, an error, a kill) leaves the previous run's curves and metrics beside the previous
checkpoint, as they were.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from contextlib import contextmanager
from dataclasses import asdict

import numpy as np
import torch

from affordtissue.config import (
    LossConfig,
    ModelConfig,
    TrainConfig,
    cache_sections,
    check_unchanged,
    device_of,
    load_params,
)
from affordtissue.constants import STORES_DIR
from affordtissue.data.cache import CachedData, StreamedData, load_cache, predict_logits
from affordtissue.data.regions import RegionRule
from affordtissue.data.samples import SampleIndex
from affordtissue.io.amp import autocast, resolve_amp
from affordtissue.io.atomic import replacing
from affordtissue.model.checkpoint import checkpoint_meta, save_checkpoint
from affordtissue.model.decoders import (
    build_decoder,
    count_parameters,
    heatmap_loss,
    output_size,
    token_grid,
)

log = logging.getLogger(__name__)


def cosine_lr(step: int, total: int, warmup: int) -> float:
    """Linear warm-up then cosine decay to zero, as a multiplier of the base lr."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def quick_metrics(logits: torch.Tensor, data: CachedData | StreamedData, rows, target=None) -> dict:
    """Cheap validation metrics at the decoder's resolution: loss parts, soft Dice, PCK."""
    target = data.targets(rows) if target is None else target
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


class TrainingDiverged(ValueError):
    """A training step or a validation pass gave a non-finite value; nothing is saved."""


def _diverged(data, what: str, epoch: int, step: int, steps: int, lr: float, rows, feats, target) -> TrainingDiverged:
    """The one line naming the step, the lr and the batch that gave a non-finite `what`."""
    ids = [str(i) for i in data.index.columns["sample_id"][np.asarray(rows, np.int64)]]
    shown = ", ".join(ids[:8]) + (f", ... ({len(ids)} samples)" if len(ids) > 8 else "")
    bad_feats = not all(bool(torch.isfinite(f).all()) for f in feats)
    bad_target = not bool(torch.isfinite(target).all())
    inputs = ("non-finite " + " and ".join(n for n, b in (("features", bad_feats), ("targets", bad_target)) if b)
              if bad_feats or bad_target else "features and targets finite")
    return TrainingDiverged(f"{data.index.path}: training stopped at epoch {epoch + 1}, step {step + 1}/{steps}: "
                            f"{what}; lr {lr:.4g}; batch {shown}; {inputs}; no checkpoint written")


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


def train_decoder(data: CachedData | StreamedData, decoder: str, model_cfg: ModelConfig, loss_cfg: LossConfig,
                  train_cfg: TrainConfig, device, live=None, seed: int | None = None, after_epoch=None):
    """Train a decoder; returns (best model, model args, history list of per-epoch dicts).
    `after_epoch()` runs after each epoch (an exception from it stops training)."""
    seed = train_cfg.seed if seed is None else seed
    torch.manual_seed(seed)
    rows_tr = train_rows(data.index, train_cfg.use_views)
    rows_va = data.index.select("val", views=False)
    if len(rows_tr) == 0:
        raise ValueError(f"{data.index.path}: no training samples")
    model_args = dict(decoder=decoder, feat_channels=data.feat_channels, feat_grids=data.feat_grids,
                      text_dim=int(data.text_table.shape[1]), **asdict(model_cfg))
    out_size = output_size(data.feat_grids, model_cfg.tokens, model_cfg.patch)
    if data.target_size != out_size:
        raise ValueError(
            f"{data.index.path}: targets.px {data.target_size} does not match the decoder output "
            f"{out_size} (feature grid {token_grid(data.feat_grids, model_cfg.tokens)} x model.patch {model_cfg.patch}); set targets.px to {list(out_size)}")
    model = build_decoder(**model_args).to(device)
    model.text.set_prompt_stats(data.text_table[np.unique(data.text_rows[rows_tr])])
    log.info("decoder %s: %d trainable parameters; %d train samples (views %s), %d val; autocast %s",
             decoder, count_parameters(model), len(rows_tr), train_cfg.use_views, len(rows_va),
             resolve_amp(train_cfg.amp, device))
    opt = torch.optim.AdamW(model.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    steps_per_epoch = math.ceil(len(rows_tr) / train_cfg.batch_size)
    total = steps_per_epoch * train_cfg.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: cosine_lr(s, total, train_cfg.warmup_epochs * steps_per_epoch))
    gen = torch.Generator().manual_seed(seed)
    amp = resolve_amp(train_cfg.amp, device)  # the decoder's forward pass; the loss stays float32
    scaler = torch.amp.GradScaler(torch.device(device).type, enabled=amp == "fp16")
    best_score, best_state, history = -math.inf, None, []
    for epoch in range(train_cfg.epochs):
        model.train()
        t0 = time.perf_counter()
        perm = data.epoch_order(rows_tr, gen)
        losses = []
        bs = train_cfg.batch_size
        for step, (feats, text, target) in enumerate(data.batches(perm, bs, device)):
            with autocast(amp, device):
                logits = model(feats, text)
            loss = heatmap_loss(logits.float(), target, loss_cfg)
            opt.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            # One host sync a step reads the loss and the gradient norm together. Under fp16 loss
            # scaling, non-finite gradients are the scaler's to skip; only the loss is checked then.
            if scaler.is_enabled():
                value, norm = loss.detach().item(), 0.0
            else:
                grad_norm = torch.nn.utils.get_total_norm([q.grad for q in model.parameters() if q.grad is not None])
                value, norm = torch.stack([loss.detach(), grad_norm.to(loss.device)]).tolist()
            if not (math.isfinite(value) and math.isfinite(norm)):
                what = f"loss {value}" if not math.isfinite(value) else f"loss {value:.4g}, gradient norm {norm}"
                raise _diverged(data, what, epoch, step, steps_per_epoch, opt.param_groups[0]["lr"],
                                perm[step * bs:(step + 1) * bs], feats, target)
            scaler.step(opt)
            scaler.update()
            sched.step()
            losses.append(value)
        rec = {"epoch": epoch, "train_loss": float(np.mean(losses)), "lr": opt.param_groups[0]["lr"],
               "epoch_s": time.perf_counter() - t0}
        if len(rows_va):
            logits = predict_logits(model, data, rows_va, device)
            target = data.targets(rows_va)
            rec["val_loss"] = float(heatmap_loss(logits, target, loss_cfg))
            if not math.isfinite(rec["val_loss"]):
                bad = [name for name, t in (("logits", logits), ("targets", target)) if not bool(torch.isfinite(t).all())]
                raise TrainingDiverged(f"{data.index.path}: training stopped at epoch {epoch + 1}: validation loss "
                                       f"{rec['val_loss']} over {len(rows_va)} val samples (non-finite "
                                       f"{' and '.join(bad) or 'loss only'}); no checkpoint written")
            rec.update({f"val_{k}": v for k, v in quick_metrics(logits, data, rows_va, target).items()})
        score = selection_score(rec, train_cfg.select_metric)
        # Ties (PCK is coarse on small val sets) go to the later epoch: lower loss, same hits.
        if score >= best_score:
            best_score, rec["best"] = score, True
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        history.append(rec)
        if live is not None:
            # What a user compares across runs: losses and validation metrics. The lr schedule and
            # the epoch's wall time would show as a change on every `dvc metrics diff`. Names
            # without '@' and '.': DVC's plot templates read them as syntax (no smoothed line).
            for k, v in rec.items():
                if k not in ("epoch", "best", "lr", "epoch_s"):
                    name = k.replace("@", "_").replace(".", "_")
                    live.log_metric(name if k.startswith("val_") else f"train/{name}", v)
            live.next_step()
        log.info("epoch %d/%d: %s", epoch + 1, train_cfg.epochs, ", ".join(
            f"{k} {v:.4g}" for k, v in rec.items() if k not in ("epoch", "best") and isinstance(v, float)))
        if after_epoch is not None:
            after_epoch()
    if best_state is None:  # every epoch's selection score was NaN
        raise TrainingDiverged(f"{data.index.path}: no epoch has a finite train.select_metric "
                               f"{train_cfg.select_metric!r} score; no checkpoint written")
    model.load_state_dict(best_state)
    model.eval()
    return model, model_args, history


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--samples", default="data/decoded/samples.h5")
    p.add_argument("--stores", default=STORES_DIR, help="folder of the embedding stores")
    p.add_argument("--out", default="models/full/model.safetensors")
    p.add_argument("--live", default="dvclive/train", help="DVCLive folder ('' for none)")


@contextmanager
def live_logger(folder: str):
    """A DVCLive logger writing into a temporary folder beside `folder`, which replaces `folder`
    when the block ends without an exception, and is removed (leaving `folder` as it was) when
    it raises; None for no folder (''). The caller ends the logger (`Live.end`)."""
    if not folder:
        yield None
        return
    from dvclive import Live

    with replacing(folder, folder=True) as tmp:
        # dvc.yaml declares the stage's metrics and plots itself: DVCLive must not rewrite it.
        yield Live(str(tmp), report=None, save_dvc_exp=False, dvcyaml=None)


def run(args) -> int:
    params = load_params(args.params)
    prompt, train_cfg = params.prompt, params.train
    device = device_of(params)
    data = load_cache(args.samples, args.stores, **cache_sections(params))
    with live_logger(args.live) as live:  # moved into place after the checkpoint is written
        t0 = time.perf_counter()
        # params.yaml edited while this trains (see below): stop at the epoch's end, not the run's
        model, model_args, history = train_decoder(
            data, params.decoder, params.model, params.loss, train_cfg, device, live=live,
            after_epoch=lambda: check_unchanged(params, "checkpoint and training curves", quick=True))
        log.info("trained in %.1f s (%d epochs)", time.perf_counter() - t0, len(history))
        if live is not None:
            live.end()
        meta = checkpoint_meta(data, prompt.drop, history, train_cfg, RegionRule.from_config(params.eval))
        if data.streamed:  # the sample order the weights came from (in memory: a permutation per epoch)
            c = params.cache
            meta["streamed"] = {"window_shards": c.window_shards, "shard_rows": data.shard_rows}
        # params.yaml edited (a `dvc exp run -S` in this workspace) while this ran: DVC would
        # record the new values for weights trained with the old ones.
        check_unchanged(params, "checkpoint and training curves")
        save_checkpoint(args.out, model, model_args, meta)
    log.info("checkpoint: %s", args.out)
    return 0
