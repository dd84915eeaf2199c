"""One ablation variant and seed: params overrides -> train the decoder on the shared caches -> score.

Variants are named sets of dotted-key overrides in params.yaml `ablations.variants`, applied on
top of `ablations.base` (the full model as the paper defines it). The base pins every choice the
variants change, so `dvc exp run -S decoder=cross_attn` (which changes the main model) does not
rerun the ablation matrix.
"""

from __future__ import annotations

import argparse
import logging
import time

from .config import apply_overrides, load_params, resolve_device, section
from .atomic import write_json
from .evaluate import evaluate_model
from .models import count_parameters
from .train import load_cached, store_path, train_decoder

log = logging.getLogger(__name__)


def variant_params(params: dict, variant: str, seed: int) -> dict:
    """params with the ablation base, the variant's overrides and the seed applied."""
    ab = params.get("ablations", {})
    variants = ab.get("variants", {})
    if variant not in variants:
        raise ValueError(f"unknown ablation variant {variant!r}; params.yaml has {sorted(variants)}")
    out = apply_overrides(params, dict(ab.get("base", {})))
    out = apply_overrides(out, dict(variants[variant] or {}))
    return apply_overrides(out, {"train.seed": int(seed)})


def run_variant(params: dict, variant: str, seed: int, samples: str, stores: str, device=None,
                with_records: bool = False):
    """Train and score one variant; returns the metrics document written for it (and, with
    `with_records`, the per-frame records as a second value)."""
    p = variant_params(params, variant, seed)
    t_cfg, v_cfg, prompt = section(p, "text_encoder"), section(p, "vision_encoder"), section(p, "prompt")
    train_cfg = section(p, "train")
    device = device or resolve_device(p.get("device", "auto"))
    data = load_cached(samples, store_path(stores, "text", t_cfg.name),
                       store_path(stores, "video", v_cfg.name, v_cfg.context), prompt.drop,
                       vision={"encoder": v_cfg.name, "context": v_cfg.context}, text_encoder=t_cfg.name,
                       targets=section(p, "targets"))
    t0 = time.perf_counter()
    model, model_args, history = train_decoder(data, p.get("decoder", "adaln"), section(p, "model"),
                                               section(p, "loss"), train_cfg, device)
    train_s = time.perf_counter() - t0
    eval_cfg = section(p, "eval")
    summary, records, _, _ = evaluate_model(model, data, device, eval_cfg.threshold, eval_cfg.batch_size,
                                            split=eval_cfg.split, relative=eval_cfg.relative)
    best = next(h for h in reversed(history) if h.get("best"))
    summary["run"] = {
        "variant": variant, "seed": int(seed),
        "overrides": params["ablations"]["variants"][variant] or {},
        "decoder": model_args["decoder"], "parameters": count_parameters(model),
        "text_encoder": t_cfg.name, "text_weights": data.text_attrs.get("weights"),
        "vision_encoder": v_cfg.name, "vision_weights": data.video_attrs.get("weights"),
        "context": v_cfg.context, "prompt_drop": list(prompt.drop), "use_views": train_cfg.use_views,
        "best_epoch": best["epoch"], "train_s": round(train_s, 2),
    }
    o = summary["overall"]
    log.info("%s seed %d: pck@0.1 %.3f dice %.3f hd %.1f (%.1f s)", variant, seed, o["pck@0.1"], o["dice"], o["hd"], train_s)
    return (summary, records) if with_records else summary


def aggregate(per_seed: dict) -> dict:
    """Mean and sample standard deviation over seeds of every overall metric."""
    import numpy as np

    keys = [k for k in next(iter(per_seed.values()))["overall"] if k != "n"]
    vals = {k: np.array([s["overall"][k] for s in per_seed.values()], float) for k in keys}
    mean = {k: round(float(v.mean()), 6) for k, v in vals.items()}
    std = {k: round(float(v.std(ddof=1)) if len(v) > 1 else 0.0, 6) for k, v in vals.items()}
    return {"mean": mean, "std": std}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--variant", required=True)
    p.add_argument("--seeds", type=int, nargs="*", default=None, help="default: params ablations.seeds")
    p.add_argument("--samples", default="data/decoded/samples.h5")
    p.add_argument("--stores", default="data/embeddings")
    p.add_argument("--out", required=True)


def run(args) -> int:
    params = load_params(args.params)
    seeds = args.seeds if args.seeds else params.get("ablations", {}).get("seeds", [0])
    per_seed = {str(s): run_variant(params, args.variant, s, args.samples, args.stores) for s in seeds}
    first = next(iter(per_seed.values()))
    doc = {"variant": args.variant, "overrides": first["run"]["overrides"], "seeds": list(seeds),
           **aggregate(per_seed), "runs": per_seed}
    write_json(args.out, doc)
    return 0
