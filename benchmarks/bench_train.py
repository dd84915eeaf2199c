"""Decoder training from the cache vs with the frozen encoders in the loop, on the same samples.

Needs the default pipeline's caches (`dvc repro embed_video embed_text` or `make run` first).
Prints, in one run: seconds per epoch from the cache; seconds per epoch with the frozen video and
text encoders run on every sample of the epoch (measured on a subset of batches and scaled to the
epoch, plus the same decoder steps); their ratio (target >= 100x); and the wall time of the
default training run (params.yaml `train`; target < 5 minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from affordtissue.config import cache_sections, load_params, section  # noqa: E402
from affordtissue.data.cache import load_cache
from affordtissue.data.prompts import build_prompt
from affordtissue.data.samples import read_clips
from affordtissue.encoders.text import load_text_encoder  # noqa: E402
from affordtissue.encoders.video import load_video_encoder  # noqa: E402
from affordtissue.pipeline.train import train_decoder, train_rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    ap.add_argument("--samples", default=str(ROOT / "data/decoded/samples.h5"))
    ap.add_argument("--stores", default=str(ROOT / "data/embeddings"))
    ap.add_argument("--live-batches", type=int, default=4, help="batches run through the encoders")
    args = ap.parse_args()
    torch.set_num_threads(2)
    params = load_params(args.params)
    t_cfg, v_cfg = section(params, "text_encoder"), section(params, "vision_encoder")
    model_cfg, loss_cfg, train_cfg = section(params, "model"), section(params, "loss"), section(params, "train")
    data = load_cache(args.samples, args.stores, **cache_sections(params))
    rows = train_rows(data.index, train_cfg.use_views)
    bs = train_cfg.batch_size
    print(f"default data: {len(rows)} training samples, batch {bs}, {v_cfg.name} ({v_cfg.weights_for(v_cfg.name)}) + "
          f"{t_cfg.name}; torch threads {torch.get_num_threads()}")

    # 1. The default training run, from the cache (its per-epoch times give the cached epoch).
    t0 = time.perf_counter()
    _, _, hist = train_decoder(data, params["decoder"], model_cfg, loss_cfg, train_cfg, "cpu")
    total = time.perf_counter() - t0
    epoch_cached = float(np.median([h["epoch_s"] for h in hist]))

    # 2. The same epoch with the frozen encoders in the loop: encoder time per sample on a few
    # real batches, scaled to the epoch, plus the decoder's own epoch time.
    venc = load_video_encoder(v_cfg.name, v_cfg.weights_for(v_cfg.name), v_cfg.stages_for(v_cfg.name), v_cfg.seed,
                              "cpu", v_cfg.amp)
    tenc = load_text_encoder(t_cfg.name, t_cfg.siglip2_model, "cpu")
    n_live = min(len(rows), args.live_batches * bs)
    live_rows = np.sort(rows[:n_live])
    t1 = time.perf_counter()
    for i in range(0, n_live, bs):
        chunk = live_rows[i:i + bs]
        clips = read_clips(args.samples, int(chunk[0]), int(chunk[-1]) + 1)[chunk - chunk[0]]
        with torch.inference_mode():
            venc.embed(clips, v_cfg.context)
        tenc.encode([build_prompt(t_cfg.template, t_cfg.surgery, str(t), str(a))
                     for t, a in zip(data.index.columns["tool"][chunk], data.index.columns["action"][chunk])])
    per_sample = (time.perf_counter() - t1) / n_live
    epoch_live = per_sample * len(rows) + epoch_cached
    print(f"epoch from the cache:            {epoch_cached:8.2f} s")
    print(f"epoch with encoders in the loop: {epoch_live:8.2f} s  ({per_sample * 1e3:.1f} ms/sample for the "
          f"encoders, measured on {n_live} samples)")
    print(f"ratio: {epoch_live / epoch_cached:.0f}x (target >= 100x)")
    # The paper's clip (32 frames at 224x224) through the same encoder: what the cache saves there.
    paper = np.random.default_rng(0).integers(0, 256, (2, 32, 224, 224, 3), dtype=np.uint8)
    with torch.inference_mode():
        venc.embed(paper[:1], v_cfg.context)  # warm-up
        t2 = time.perf_counter()
        venc.embed(paper, v_cfg.context)
    per_paper = (time.perf_counter() - t2) / len(paper)
    print(f"at the paper's clip (32x224x224): {per_paper:.2f} s/clip -> epoch with encoders "
          f"{per_paper * len(rows) + epoch_cached:.0f} s, ratio {(per_paper * len(rows) + epoch_cached) / epoch_cached:.0f}x")
    print(f"default training run: {total:.1f} s for {train_cfg.epochs} epochs (target < 300 s on 2 cores)")


if __name__ == "__main__":
    main()
