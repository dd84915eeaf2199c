"""One ablation variant and seed: params overrides -> train the decoder on the shared caches -> score.

Variants are named sets of dotted-key overrides in params.yaml `ablations.variants`, applied on
top of `ablations.base` (the full model as the paper defines it). The base pins every choice the
variants change, so `dvc exp run -S decoder=cross_attn` (which changes the main model) does not
rerun the ablation matrix.

`ablations.workers` > 1 runs a variant's seeds in that many spawned worker processes: on several
CUDA devices seed i (its position in the list) runs on cuda:(i % count); on the CPU the cores are
split between the workers (io/cores.py: the usable cores // workers each). Each seed's training and
scoring are the same computation as in the serial run (docs/training.md, Parallel seeds).
"""

from __future__ import annotations

import argparse
import logging
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

from affordtissue.config import (
    cache_sections,
    check_unchanged,
    device_of,
    load_params,
    variant_params,
)
from affordtissue.constants import STORES_DIR
from affordtissue.data.cache import load_cache
from affordtissue.data.regions import RegionRule
from affordtissue.evaluation.scoring import evaluate_model
from affordtissue.io.atomic import write_json
from affordtissue.io.cores import threads_per_process
from affordtissue.io.distributed import seed_devices
from affordtissue.model.decoders import count_parameters
from affordtissue.pipeline.train import train_decoder

log = logging.getLogger(__name__)


# Per-frame fields each seed's document keeps (under "frames"): what the report's paired event
# bootstrap of a variant against the full model reads.
FRAME_FIELDS = ("sample_id", "event_id", "pck@0.1", "assd")


def frame_records(records: list[dict]) -> list[dict]:
    """The FRAME_FIELDS of each per-frame record (floats rounded to 6 decimals)."""
    return [{k: round(r[k], 6) if isinstance(r[k], float) else r[k] for k in FRAME_FIELDS} for r in records]


def run_variant(params: dict, variant: str, seed: int, samples: str, stores: str, device=None,
                with_records: bool = False, data=None):
    """Train and score one variant; returns the metrics document written for it, its per-frame
    PCK@0.1 and ASSD under "frames" (and, with `with_records`, the full per-frame records as a
    second value). `data`: the variant's cache, already loaded (`load_cache`; the seed does not
    change what it holds), else it is loaded here."""
    p = variant_params(params, variant, seed)
    t_cfg, v_cfg, prompt = p.text_encoder, p.vision_encoder, p.prompt
    train_cfg = p.train
    device = device or device_of(p)
    data = data if data is not None else load_cache(samples, stores, **cache_sections(p))
    t0 = time.perf_counter()
    model, model_args, history = train_decoder(data, p.decoder, p.model,
                                               p.loss, train_cfg, device)
    train_s = time.perf_counter() - t0
    eval_cfg = p.eval
    summary, records, _, _ = evaluate_model(model, data, device, RegionRule.from_config(eval_cfg), eval_cfg.batch_size,
                                            split=eval_cfg.split)
    best = next(h for h in reversed(history) if h.get("best"))
    summary["run"] = {
        "variant": variant, "seed": int(seed),
        "overrides": params.ablations.variants[variant] or {},
        "decoder": model_args["decoder"], "parameters": count_parameters(model),
        "text_encoder": t_cfg.name, "text_weights": data.text_attrs.get("weights"),
        "vision_encoder": v_cfg.name, "vision_weights": data.video_attrs.get("weights"),
        "context": v_cfg.context, "prompt_drop": list(prompt.drop), "use_views": train_cfg.use_views,
        "best_epoch": best["epoch"], "train_s": round(train_s, 2),
    }
    summary["frames"] = frame_records(records)
    o = summary["overall"]
    log.info("%s seed %d: pck@0.1 %.3f dice %.3f hd %.1f (%.1f s)", variant, seed, o["pck@0.1"], o["dice"], o["hd"], train_s)
    return (summary, records) if with_records else summary


def _seed_worker(params: dict, variant: str, seed: int, samples: str, stores: str, device: str,
                 threads: int | None):
    """One seed in a spawned worker process (module-level, so spawn can import it)."""
    import torch

    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s [seed {seed}] %(name)s: %(message)s")
    if threads:
        torch.set_num_threads(threads)
    if torch.device(device).type == "cuda" and torch.device(device).index is not None:
        torch.cuda.set_device(torch.device(device))
    return run_variant(params, variant, seed, samples, stores, device=device)


def run_seeds(params: dict, variant: str, seeds, samples: str, stores: str, workers: int) -> dict:
    """{str(seed): metrics document} of every seed, serially (workers 1) or in `workers` spawned
    processes; the same documents either way (but train_s, the wall time)."""
    import torch

    if workers <= 1 or len(seeds) <= 1:
        # One load (verification, decompression) for every seed: training reads the cache, never
        # writes it, so each seed computes what a fresh load would give it (the workers' path).
        data = load_cache(samples, stores, **cache_sections(variant_params(params, variant, seeds[0])))
        per_seed = {}
        for k, s in enumerate(seeds):
            log.info("%s: seed %d (%d of %d)", variant, s, k + 1, len(seeds))
            per_seed[str(s)] = run_variant(params, variant, s, samples, stores, data=data)
        return per_seed
    n = min(workers, len(seeds))
    devices = seed_devices(device_of(params), len(seeds), torch.cuda.device_count())
    threads = threads_per_process(n) if all(d == "cpu" for d in devices) else None
    log.info("%s: %d seeds in %d worker processes on %s%s", variant, len(seeds), n, sorted(set(devices)),
             f", {threads} torch threads each" if threads else "")
    with ProcessPoolExecutor(max_workers=n, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(_seed_worker, params, variant, int(s), str(samples), str(stores), d, threads)
                   for s, d in zip(seeds, devices)]
        return {str(s): f.result() for s, f in zip(seeds, futures)}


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
    p.add_argument("--stores", default=STORES_DIR)
    p.add_argument("--out", required=True, help="metrics file: the mean and sd over seeds")
    p.add_argument("--runs-out", required=True, help="per-seed results (overall, per pair, the run, per-frame PCK@0.1 and ASSD)")


def run(args) -> int:
    params = load_params(args.params)
    ab = params.ablations
    seeds = args.seeds if args.seeds else [int(s) for s in ab.seeds]
    per_seed = run_seeds(params, args.variant, seeds, args.samples, args.stores, ab.workers)
    first = next(iter(per_seed.values()))
    check_unchanged(params, f"metrics of {args.variant}")
    # What `dvc metrics diff` / `dvc exp show` compare: the variant's mean and sd over seeds.
    write_json(args.out, {"seeds": len(seeds), **aggregate(per_seed)})
    write_json(args.runs_out, {"variant": args.variant, "overrides": first["run"]["overrides"],
                               "seeds": list(seeds), **aggregate(per_seed), "runs": per_seed})
    return 0
