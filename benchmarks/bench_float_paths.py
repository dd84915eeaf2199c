"""The ablation matrix's conclusions under several float paths of one machine.

For each float path (an environment a child process starts with), train and score the full model
and every ablation the report compares with it, for every seed of `ablations.seeds`, on the
stores in the workspace (`make run` or `dvc repro` first), and print per ablation the gap to the
full model on PCK@0.1 against the summed seed sds of the two, with the verdict "beyond" (gap
larger) or "within". The ablation runs are those of the `ablate` stage (`ablate.run_seeds`).

Paths (`--paths`, default all three):

- `default`: the machine's defaults (torch's thread count, the CPU's best kernels);
- `threads1`: one torch thread (`OMP_NUM_THREADS=1`): oneDNN and MKL sum in another order;
- `lower-isa`: the kernels one level below the machine's (`ATEN_CPU_CAPABILITY`,
  `ONEDNN_MAX_CPU_ISA`, `MKL_ENABLE_INSTRUCTIONS`: AVX512 -> AVX2, AVX2 -> SSE4.2/default).

Each child reports the capability torch and oneDNN ran with (a probe under `ONEDNN_VERBOSE`), so
a path that did not take effect shows. By default the stores are the workspace's, so what varies
is the decoder's training and scoring; `--embed` also rebuilds, under each path, the text stores
and the video stores the variants read (a CPU's floats change the stores too), into a temporary
folder, from the workspace's decoded samples.

    python benchmarks/bench_float_paths.py [--paths default threads1 lower-isa] [--embed] [--out floats.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# The ablations the report holds against the full model (reports/ablations.md).
COMPARED = ("no_language", "no_tool", "no_action", "no_previous_frames", "pixels_control")
_LOWER = {  # capability -> the environment of the kernels one level below it
    "AVX512": {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_ENABLE_INSTRUCTIONS": "AVX2"},
    "AVX2": {"ATEN_CPU_CAPABILITY": "default", "ONEDNN_MAX_CPU_ISA": "SSE41", "MKL_ENABLE_INSTRUCTIONS": "SSE4_2"},
}
_PROBE = ("import torch; x = torch.randn(2, 8, 16, 16); torch.nn.Conv2d(8, 8, 3)(x).sum().backward(); "
          "print('capability', torch.backends.cpu.get_cpu_capability(), 'threads', torch.get_num_threads())")


def path_env(name: str, capability: str) -> dict:
    """The environment variables a float path sets."""
    if name == "default":
        return {}
    if name == "threads1":
        return {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    if name == "lower-isa":
        if capability not in _LOWER:
            raise SystemExit(f"lower-isa: no lower kernels known below capability {capability}")
        return dict(_LOWER[capability])
    raise SystemExit(f"unknown float path {name!r}; choose default, threads1, lower-isa")


def probe(env: dict) -> dict:
    """What a process under `env` runs with: torch's capability and threads, oneDNN's ISA."""
    out = subprocess.run([sys.executable, "-c", _PROBE], env={**os.environ, **env, "ONEDNN_VERBOSE": "1"},
                         capture_output=True, text=True, timeout=300, check=True).stdout
    isa = next((line.split("isa:", 1)[1].strip() for line in out.splitlines() if "isa:" in line), "?")
    cap = next((line for line in out.splitlines() if line.startswith("capability")), "").split()
    return {"torch": cap[1] if len(cap) > 1 else "?", "threads": int(cap[3]) if len(cap) > 3 else None, "onednn": isa}


def embed_stores(params: dict, samples: str, stores: Path, variants) -> dict:
    """Build the text stores and the video stores `variants` read into `stores` (this process's
    float path); seconds per store."""
    from affordtissue.config import device_of, section, variant_params
    from affordtissue.constants import TEXT_STORES, store_path
    from affordtissue.pipeline.embed import embed_text_stores, embed_video_store

    timings = {}
    t = time.perf_counter()
    embed_text_stores(params, stores / TEXT_STORES)
    timings["text"] = round(time.perf_counter() - t, 1)
    clip = section(params, "clip")
    for key in sorted({(section(p, "vision_encoder").name, section(p, "vision_encoder").context)
                       for p in (variant_params(params, v, 0) for v in variants)}):
        v = section(params, "vision_encoder")
        name, context = key
        t = time.perf_counter()
        embed_video_store(samples, store_path(stores, "video", name, context), name=name,
                          weights=v.weights_for(name), stages=v.stages_for(name), seed=v.seed, context=context,
                          batch_size=v.batch_size, amp=v.amp, clip_cfg=clip, device=device_of(params))
        timings[f"{name}_{context}"] = round(time.perf_counter() - t, 1)
    return timings


def child(params_path: str, samples: str, stores: str, variants, out: str, embed_into: str | None) -> int:
    """Every variant's seeds in this process (the float path is its environment); with
    `embed_into`, on stores built there first under the same path."""
    from affordtissue.config import load_params, section
    from affordtissue.pipeline.ablate import aggregate, run_seeds

    params = load_params(params_path)
    seeds = [int(s) for s in section(params, "ablations").seeds]
    doc = {}
    if embed_into:
        doc["_embed_s"] = embed_stores(params, samples, Path(embed_into), variants)
        stores = embed_into
    for v in variants:
        t = time.perf_counter()
        per_seed = run_seeds(params, v, seeds, samples, stores, workers=1)
        doc[v] = {"pck@0.1": {s: r["overall"]["pck@0.1"] for s, r in per_seed.items()}, **aggregate(per_seed),
                  "wall_s": round(time.perf_counter() - t, 1)}
    Path(out).write_text(json.dumps(doc, indent=1))
    return 0


def verdicts(doc: dict) -> list[dict]:
    """Per compared ablation: the gap to the full model, the summed sds, beyond or within."""
    full = doc["full"]
    rows = []
    for v in COMPARED:
        if v not in doc:
            continue
        gap = full["mean"]["pck@0.1"] - doc[v]["mean"]["pck@0.1"]
        sds = full["std"]["pck@0.1"] + doc[v]["std"]["pck@0.1"]
        rows.append({"variant": v, "mean": doc[v]["mean"]["pck@0.1"], "sd": doc[v]["std"]["pck@0.1"],
                     "gap": round(gap, 4), "summed_sd": round(sds, 4), "beyond": bool(gap > sds)})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", nargs="+", default=["default", "threads1", "lower-isa"])
    ap.add_argument("--params", default=str(REPO / "params.yaml"))
    ap.add_argument("--samples", default=str(REPO / "data" / "decoded" / "samples.h5"))
    ap.add_argument("--stores", default=str(REPO / "data" / "embeddings"))
    ap.add_argument("--variants", nargs="+", default=["full", *COMPARED])
    ap.add_argument("--embed", action="store_true",
                    help="rebuild the stores the variants read under each path (else the workspace's)")
    ap.add_argument("--out", default=None, help="JSON file of every path's runs and verdicts")
    ap.add_argument("--embed-into", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child(args.params, args.samples, args.stores, args.variants, args.child, args.embed_into)

    import torch

    cap = torch.backends.cpu.get_cpu_capability()
    print(f"CPU capability {cap}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; "
          f"stores {'rebuilt under each path' if args.embed else args.stores}")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.paths:
            env = path_env(name, cap)
            ran = probe(env)
            print(f"\n== {name}: {' '.join(f'{k}={v}' for k, v in env.items()) or '(no variables)'}; "
                  f"torch {ran['torch']}, {ran['threads']} threads, oneDNN {ran['onednn']}", flush=True)
            out = Path(tmp) / f"{name}.json"
            t = time.perf_counter()
            embed = ["--embed-into", str(Path(tmp) / f"stores-{name}")] if args.embed else []
            subprocess.run([sys.executable, __file__, "--child", str(out), "--params", args.params,
                            "--samples", args.samples, "--stores", args.stores, "--variants", *args.variants, *embed],
                           env={**os.environ, **env}, check=True, timeout=6 * 3600)
            doc = json.loads(out.read_text())
            embed_s = doc.pop("_embed_s", None)
            rows = verdicts(doc)
            results[name] = {"env": env, "ran_with": ran, "wall_s": round(time.perf_counter() - t, 1),
                             "embed_s": embed_s, "runs": doc, "verdicts": rows}
            f = doc["full"]
            print(f"full {f['mean']['pck@0.1']:.3f} ± {f['std']['pck@0.1']:.3f} ({results[name]['wall_s']:.0f} s"
                  f"{f'; stores rebuilt: {embed_s}' if embed_s else ''})")
            print("| ablation | PCK@0.1 | gap to full | summed sd | |\n|---|---|---|---|---|")
            for r in rows:
                print(f"| {r['variant']} | {r['mean']:.3f} ± {r['sd']:.3f} | {r['gap']:+.3f} | {r['summed_sd']:.3f} | "
                      f"{'beyond' if r['beyond'] else '**within**'} |")
    held = all(r["beyond"] for res in results.values() for r in res["verdicts"])
    print(f"\nevery ablation below the full model beyond the summed sds under every path: {'yes' if held else 'no'}")
    if args.out:
        Path(args.out).write_text(json.dumps({"capability": cap, "paths": results, "held": held}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
