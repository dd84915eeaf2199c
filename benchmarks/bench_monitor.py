"""Safety-monitor latency on this machine: per frame, split into resize, encoder, decoder, region.

Two settings: the embedded default clip (params.yaml `clip`, `vision_encoder`, `model`) and
the paper's (32 frames at stride 8, 224x224). The decoder is randomly initialised (its cost
does not depend on its weights), the video encoder is swin3d_t with a seeded random init (as
the default params), the text encoder MiniLM (its embedding is computed once per pair, so it
is not part of the per-frame cost). Frames are 426x240 (the synthetic benchmark's size) with a
tip moving across them; the prediction is refreshed every frame (`--refresh-every` 1, the
worst case) unless told otherwise. Prints one table row per setting.

    python benchmarks/bench_monitor.py [--frames 20] [--paper-frames 4] [--threads 2] [--device cpu]
"""

from __future__ import annotations

import argparse
import logging
import platform
import time
from dataclasses import asdict

import numpy as np
import torch

from affordtissue.config import load_params, resolve_device, section
from affordtissue.encoders.text import load_text_encoder
from affordtissue.encoders.video import load_video_encoder
from affordtissue.inference.predictor import AffordancePredictor
from affordtissue.inference.safety import MonitorConfig, SafetyMonitor
from affordtissue.model.decoders import build_decoder, count_parameters

PAPER_CLIP = {"frames": 32, "stride": 8, "px": [224, 224]}


def build_predictor(clip: dict, params: dict, device) -> AffordancePredictor:
    """A predictor with a random-init decoder sized by params `model` for this clip's features."""
    v, m = section(params, "vision_encoder"), section(params, "model")
    venc = load_video_encoder(v.name, v.weights_for(v.name), v.stages_for(v.name), v.seed, device, v.amp)
    shapes = venc.feature_shapes(clip["frames"], clip["px"], v.context)
    tenc = load_text_encoder(section(params, "text_encoder").name, "", device)
    model_args = {"decoder": params["decoder"], "feat_channels": [s[0] for s in shapes],
                  "feat_grids": [list(s[1:]) for s in shapes],
                  "text_dim": int(tenc.info["dim"]), **asdict(m)}
    torch.manual_seed(0)
    model = build_decoder(**model_args).to(device).eval()
    grid = shapes[-1 if m.tokens == "coarse" else 0][1:]  # the token grid
    meta = {"video_store": {**venc.info, "context": v.context, "dtype": "float16"},
            "text_store": {**tenc.info, "template": section(params, "text_encoder").template,
                           "surgery": section(params, "text_encoder").surgery},
            "samples": {"clip": clip, "targets": {"px": [grid[0] * m.patch, grid[1] * m.patch]}},
            "prompt_drop": [], "region": {"threshold": section(params, "eval").threshold,
                                          "threshold_mode": section(params, "eval").threshold_mode}}
    p = AffordancePredictor(model, model_args, meta, venc, tenc, device)
    p._check_shapes("benchmark")
    print(f"  encoder {v.name} ({venc.info['params']:,} params used, amp {v.amp}), features {shapes}; "
          f"decoder {model_args['decoder']} {count_parameters(model):,} params, output {p.target_size}")
    return p


def frames_and_tips(n: int, height: int = 240, width: int = 426, seed: int = 0):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (height // 8, width // 8, 3), dtype=np.uint8)
    base = np.kron(base, np.ones((8, 8, 1), np.uint8))[:height, :width]
    frames = [np.roll(base, 2 * i, axis=1) for i in range(n)]
    tips = [(40.0 + 300.0 * i / max(n - 1, 1), 120.0) for i in range(n)]
    return frames, tips


def bench(name: str, clip: dict, params: dict, n: int, refresh_every: int, device) -> dict:
    print(f"{name}: clip {clip['frames']} frames x stride {clip['stride']} at {clip['px'][0]}x{clip['px'][1]}")
    predictor = build_predictor(clip, params, device)
    monitor = SafetyMonitor(predictor, "hook", "dissect", MonitorConfig(refresh_every=refresh_every))
    frames, tips = frames_and_tips(n + 1)
    monitor.update(frames[0], tips[0])  # warm-up: first prediction, text embedding, allocator
    rows, walls = [], []
    for f, tip in zip(frames[1:], tips[1:]):
        t0 = time.perf_counter()
        s = monitor.update(f, tip)
        if device.type == "cuda":
            torch.cuda.synchronize()
        walls.append(time.perf_counter() - t0)
        rows.append(s.timings)
    ms = lambda key: 1000 * float(np.mean([r.get(key, 0.0) for r in rows]))  # noqa: E731
    total = 1000 * float(np.mean(walls))
    out = {"setting": name, "frames": n, "refresh_every": refresh_every, "total_ms": total,
           "p90_ms": 1000 * float(np.percentile(walls, 90)), "fps": 1000 / total, "resize_ms": ms("resize"),
           "encoder_ms": ms("encoder"), "decoder_ms": ms("decoder"), "region_ms": ms("region")}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--frames", type=int, default=20, help="timed frames at the default clip")
    ap.add_argument("--paper-frames", type=int, default=4, help="timed frames at the paper's clip")
    ap.add_argument("--refresh-every", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    params = load_params(args.params)
    clip = section(params, "clip")
    print(f"device {device}; torch {torch.__version__}, {torch.get_num_threads()} CPU threads; "
          f"{platform.processor() or platform.machine()}")
    results = [bench("default", {"frames": clip.frames, "stride": clip.stride, "px": list(clip.px)}, params,
                     args.frames, args.refresh_every, device)]
    if args.paper_frames > 0:
        results.append(bench("paper", PAPER_CLIP, params, args.paper_frames, args.refresh_every, device))
    head = ("setting", "refresh", "frame ms", "p90 ms", "frames/s", "resize", "encoder", "decoder", "region")
    print("\n| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for r in results:
        print(f"| {r['setting']} | {r['refresh_every']} | {r['total_ms']:.1f} | {r['p90_ms']:.1f} | {r['fps']:.2f} | "
              f"{r['resize_ms']:.2f} | {r['encoder_ms']:.1f} | {r['decoder_ms']:.2f} | {r['region_ms']:.2f} |")


if __name__ == "__main__":
    main()
