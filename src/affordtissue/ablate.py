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

from .atomic import write_json
from .cache import load_for_params
from .config import device_of, load_params, section, top, variant_params
from .models import count_parameters
from .scoring import evaluate_model
from .train import region_rule, train_decoder

log = logging.getLogger(__name__)


def run_variant(params: dict, variant: str, seed: int, samples: str, stores: str, device=None,
                with_records: bool = False):
    """Train and score one variant; returns the metrics document written for it (and, with
    `with_records`, the per-frame records as a second value)."""
    p = variant_params(params, variant, seed)
    t_cfg, v_cfg, prompt = section(p, "text_encoder"), section(p, "vision_encoder"), section(p, "prompt")
    train_cfg = section(p, "train")
    device = device or device_of(p)
    data = load_for_params(p, samples, stores)
    t0 = time.perf_counter()
    model, model_args, history = train_decoder(data, top(p, "decoder"), section(p, "model"),
                                               section(p, "loss"), train_cfg, device)
    train_s = time.perf_counter() - t0
    eval_cfg = section(p, "eval")
    summary, records, _, _ = evaluate_model(model, data, device, region_rule(p), eval_cfg.batch_size,
                                            split=eval_cfg.split)
    best = next(h for h in reversed(history) if h.get("best"))
    summary["run"] = {
        "variant": variant, "seed": int(seed),
        "overrides": section(params, "ablations").variants[variant] or {},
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
    p.add_argument("--out", required=True, help="metrics file: the mean and sd over seeds")
    p.add_argument("--runs-out", required=True, help="per-seed results (overall, per pair, the run)")


def run(args) -> int:
    params = load_params(args.params)
    seeds = args.seeds if args.seeds else [int(s) for s in section(params, "ablations").seeds]
    per_seed = {}
    for k, s in enumerate(seeds):
        log.info("%s: seed %d (%d of %d)", args.variant, s, k + 1, len(seeds))
        per_seed[str(s)] = run_variant(params, args.variant, s, args.samples, args.stores)
    first = next(iter(per_seed.values()))
    # What `dvc metrics diff` / `dvc exp show` compare: the variant's mean and sd over seeds.
    write_json(args.out, {"seeds": len(seeds), **aggregate(per_seed)})
    write_json(args.runs_out, {"variant": args.variant, "overrides": first["run"]["overrides"],
                               "seeds": list(seeds), **aggregate(per_seed), "runs": per_seed})
    return 0
