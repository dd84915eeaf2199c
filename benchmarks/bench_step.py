"""The decoder's training step three ways, side by side in one run: eager (what train runs),
eager on channels-last features, and the forward pass and loss under `torch.compile`.

Needs the main model's cache (`dvc repro embed_video embed_text` or `make run` first). Each way
trains a fresh decoder (seed 0) on the same batches of the `full` ablation variant; prints the
first step's seconds (the compile, for torch.compile) and the mean ms per step after two warm
passes, each way twice, interleaved.

    python benchmarks/bench_step.py [--batches 6] [--passes 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from affordtissue.config import (  # noqa: E402
    cache_sections,
    load_params,
    section,
    top,
    variant_params,
)
from affordtissue.data.cache import load_cache  # noqa: E402
from affordtissue.io.cores import process_threads  # noqa: E402
from affordtissue.model.decoders import build_decoder, heatmap_loss  # noqa: E402
from affordtissue.pipeline.train import train_rows  # noqa: E402


def make_step(data, p, batches, channels_last=False, compiled=False):
    """A training step function of a fresh decoder (the params `p` of a variant), and the batches
    in the layout it takes."""
    torch.manual_seed(0)
    model = build_decoder(top(p, "decoder"), feat_channels=data.feat_channels,
                          feat_grids=data.feat_grids, text_dim=int(data.text_table.shape[1]),
                          **asdict(section(p, "model")))
    loss_cfg = section(p, "loss")
    opt = torch.optim.AdamW(model.parameters(), lr=section(p, "train").lr)
    forward = lambda f, t, y: heatmap_loss(model(f, t), y, loss_cfg)  # noqa: E731
    if compiled:
        forward = torch.compile(forward)

    def step(feats, text, target):
        loss = forward(feats, text, target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    if channels_last:
        batches = [([f.contiguous(memory_format=torch.channels_last) for f in fs], t, y) for fs, t, y in batches]
    return step, batches


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    ap.add_argument("--samples", default=str(ROOT / "data/decoded/samples.h5"))
    ap.add_argument("--stores", default=str(ROOT / "data/embeddings"))
    ap.add_argument("--batches", type=int, default=6)
    ap.add_argument("--passes", type=int, default=3)
    args = ap.parse_args()
    process_threads()
    params = load_params(args.params)
    p = variant_params(params, "full", 0)
    data = load_cache(args.samples, args.stores, **cache_sections(p))
    bs = section(p, "train").batch_size
    rows = train_rows(data.index, section(p, "train").use_views)[:bs * args.batches]
    batches = list(data.batches(rows, bs, "cpu"))
    print(f"CPU capability {torch.backends.cpu.get_cpu_capability()}, {torch.get_num_threads()} threads; "
          f"{len(batches)} batches of {bs}, features {[tuple(f.shape[1:]) for f in batches[0][0]]}")
    ways = {"eager": {}, "channels_last": {"channels_last": True}, "compile": {"compiled": True}}
    for name in [*ways, *ways]:
        step, bb = make_step(data, p, batches, **ways[name])
        t = time.perf_counter()
        step(*bb[0])
        first = time.perf_counter() - t
        for b in bb:
            step(*b)
        t = time.perf_counter()
        for _ in range(args.passes):
            for b in bb:
                step(*b)
        ms = (time.perf_counter() - t) / (args.passes * len(bb)) * 1e3
        print(f"{name:14s} first step {first:6.2f} s, then {ms:6.1f} ms/step", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
