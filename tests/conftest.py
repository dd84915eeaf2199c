"""Shared fixtures.

`tiny_run` (session scope) builds a tiny trained run with library calls, no DVC, in about
15-30 s on two CPU cores, once per test session:

1. synthesize: 6 cases x 2 events of the synthetic benchmark at 160x96, 10 fps (32 frames per
   event: 1 s lead-in, 2 s pre-action, 0.2 s after onset), `synth.dataset.synthesize`, then the
   import stage's reader of its contract (`ingest.import_source`) into `imported/`;
2. decode: clip 4 frames at stride 2, 32x32; targets 16x16; 2 target frames per clip (train,
   val, test), one augmented view per training sample, `decode.decode_events`;
3. embed: text `minilm` (the real pretrained sentence encoder; it loads offline) and video
   `swin3d_t` with a seeded random init (weights none), stages [2, 3], bf16 autocast,
   `embed.embed_text_store` / `embed.embed_video_store`;
4. train: an adaLN decoder (dim 32, depth 1) for 8 epochs, `train.load_cached` +
   `train.train_decoder` + `train.save_checkpoint` with `train.checkpoint_meta`.

It yields a `TinyRun` with the paths and the in-memory objects. The model is undertrained and
localises poorly; use it for plumbing and parity, not for accuracy. Treat the files as
read-only: copy what a test needs to modify.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from filelock import FileLock

from affordtissue.config import cache_sections

TINY_SYNTH = dict(seed=0, cases=6, events_per_case=2, width=160, height=96, fps=10,
                  pre_action_s=2.0, lead_in_s=1.0, post_action_s=0.2)
TINY_CLIP = dict(frames=4, stride=2, px=(32, 32))
TINY_TARGETS = dict(px=(16, 16))
TINY_SAMPLING = dict(train_frames=2, val_frames=2, eval_frames=2, min_pre_action=4)
TINY_MODEL = dict(dim=32, depth=1, heads=2, text_hidden=32)
TINY_TRAIN = dict(epochs=8, batch_size=8, lr=1e-3, seed=0)
TINY_VISION = dict(name="swin3d_t", weights="none", stages=[2, 3], seed=0, amp="bf16", context="clip")
REPO = Path(__file__).resolve().parents[1]


def repo_params() -> dict:
    """The repository's params.yaml, validated (the only place defaults live), as a plain mapping a
    test may edit (load_params' Params is read-only)."""
    from affordtissue.config import load_params, thaw

    return thaw(load_params(REPO / "params.yaml"))


def cfg_of(name: str, params: dict | None = None, **overrides):
    """The typed section `name` of params (the repository's by default) with `overrides`."""
    import dataclasses

    from affordtissue.config import section

    return dataclasses.replace(section(params or repo_params(), name), **overrides)


def text_args(name: str) -> dict:
    """Keyword arguments of embed.embed_text_store for encoder `name`, the rest from params.yaml."""
    return {**dataclasses.asdict(cfg_of("text_encoder")), "name": name}


def tiny_params() -> dict:
    """The repository's params with the tiny run's settings (a whole, valid params mapping)."""
    from affordtissue.config import apply_overrides

    repo = repo_params()
    name, context = TINY_VISION["name"], TINY_VISION["context"]
    over = {f"{sec}.{k}": list(v) if isinstance(v, tuple) else v
            for sec, vals in (("synth", TINY_SYNTH), ("clip", TINY_CLIP), ("targets", TINY_TARGETS),
                              ("sampling", TINY_SAMPLING), ("model", TINY_MODEL), ("train", TINY_TRAIN))
            for k, v in vals.items()}
    over.update({"vision_encoder.weights": {**repo["vision_encoder"]["weights"], name: TINY_VISION["weights"], "r3d_18": "none"},
                 "ablations.base": {**repo["ablations"]["base"], "vision_encoder.name": name, "vision_encoder.context": context},
                 # the matrix on the tiny encoder reads its clip and frame stores
                 "stores.video": {**repo["stores"]["video"],
                                  **{f"{name}_{c}": {"encoder": name, "context": c} for c in ("clip", "frame")}},
                 "vision_encoder.name": name, "vision_encoder.context": context,
                 "vision_encoder.amp": TINY_VISION["amp"], "vision_encoder.seed": TINY_VISION["seed"],
                 "vision_encoder.stages": {**repo["vision_encoder"]["stages"], name: TINY_VISION["stages"]},
                 "device": "cpu"})
    return apply_overrides(repo, over)


def import_synthetic(synth_dir: Path, out_dir: Path, params: dict | None = None) -> Path:
    """The import stage's reading of a synthetic benchmark folder (its contract) into `out_dir`,
    with `params` (tiny_params() by default); returns the manifest it wrote."""
    from affordtissue.config import Params, apply_overrides
    from affordtissue.pipeline.ingest import import_source

    over = {"data.input": str(Path(synth_dir) / "index.csv"), "data.root": str(synth_dir)}
    import_source(Params(apply_overrides(params or tiny_params(), over)), out_dir)
    return Path(out_dir) / "manifest.csv"


@dataclass
class TinyRun:
    """Paths and objects of the tiny trained run (see the module docstring)."""

    root: Path                 # the folder holding everything below
    synth_dir: Path            # synthesize output: index.csv, clips/, videos/, tools.npz, synth_meta.json
    manifest: Path             # the import's manifest.csv (beside its tracks.npz, tips.npz)
    samples: Path              # decoded HDF5 store
    text_store: Path           # text/minilm.zarr
    video_store: Path          # video_swin3d_t_clip.zarr
    checkpoint: Path           # model.safetensors
    events: list               # manifest.Event, validated (with splits)
    data: object               # train.CachedData of the stores
    model: object              # the trained decoder (eval mode, CPU)
    model_args: dict
    meta: dict                 # the checkpoint's metadata (train.checkpoint_meta)
    configs: dict = field(default_factory=dict)  # the typed configs used: synth, clip, targets, ...
    params: dict = field(default_factory=dict)   # the whole params mapping (tiny_params())
    seconds: dict = field(default_factory=dict)  # build time per step


def build_tiny_run(root: Path) -> TinyRun:
    """Build the tiny run under `root` (see the module docstring)."""
    from affordtissue.config import section
    from affordtissue.data.cache import load_cache
    from affordtissue.data.manifest import load_manifest
    from affordtissue.data.regions import RegionRule
    from affordtissue.model.checkpoint import (
        checkpoint_meta,
        load_checkpoint,
        save_checkpoint,
    )
    from affordtissue.pipeline import train as tr
    from affordtissue.pipeline.decode import decode_events
    from affordtissue.pipeline.embed import embed_text_store, embed_video_store
    from affordtissue.synth.dataset import synthesize

    secs, t = {}, time.perf_counter()

    def lap(name):
        nonlocal t
        now = time.perf_counter()
        secs[name] = round(now - t, 2)
        t = now

    params = tiny_params()
    cfg = {name: section(params, name) for name in ("synth", "clip", "targets", "sampling", "augment", "decode",
                                                     "split", "model", "loss", "train", "text_encoder", "eval")}
    synth_dir = root / "synthetic"
    synthesize(cfg["synth"], synth_dir)
    manifest = import_synthetic(synth_dir, root / "imported", params)
    events = load_manifest(manifest, root=synth_dir, own_files=True)
    lap("synthesize")
    samples = root / "samples.h5"
    decode_events(events, samples, clip=cfg["clip"], sampling=cfg["sampling"],
                  augment=cfg["augment"], decode=cfg["decode"], split=cfg["split"], manifest_path=manifest)
    lap("decode")
    text_store, video_store = root / "text" / "minilm.zarr", root / "video_swin3d_t_clip.zarr"
    embed_text_store(text_store, **{**dataclasses.asdict(cfg["text_encoder"]), "name": "minilm"})
    v = TINY_VISION
    embed_video_store(samples, video_store, name=v["name"], weights=v["weights"], stages=v["stages"],
                      seed=v["seed"], context=v["context"], amp=v["amp"], batch_size=16, clip_cfg=cfg["clip"])
    lap("embed")
    data = load_cache(samples, root, **cache_sections(params))
    model, model_args, history = tr.train_decoder(data, "adaln", cfg["model"], cfg["loss"], cfg["train"], "cpu")
    checkpoint = root / "model.safetensors"
    save_checkpoint(checkpoint, model, model_args, checkpoint_meta(data, (), history, cfg["train"], RegionRule.from_config(section(params, "eval"))))
    _, _, meta = load_checkpoint(checkpoint)
    lap("train")
    return TinyRun(root=root, synth_dir=synth_dir, manifest=manifest, samples=samples, text_store=text_store,
                   video_store=video_store, checkpoint=checkpoint, events=events, data=data, model=model,
                   model_args=model_args, meta=meta, configs=cfg, params=params, seconds=secs)


def load_tiny_run(root: Path) -> TinyRun:
    """The TinyRun that build_tiny_run(root) built, read back from its files (another xdist
    worker built it): the same stores, checkpoint and weights."""
    from affordtissue.config import section
    from affordtissue.data.cache import load_cache
    from affordtissue.data.manifest import load_manifest
    from affordtissue.model.checkpoint import load_checkpoint

    params = tiny_params()
    cfg = {name: section(params, name) for name in ("synth", "clip", "targets", "sampling", "augment", "decode",
                                                     "split", "model", "loss", "train", "text_encoder", "eval")}
    synth_dir, manifest = root / "synthetic", root / "imported" / "manifest.csv"
    model, model_args, meta = load_checkpoint(root / "model.safetensors")
    return TinyRun(root=root, synth_dir=synth_dir, manifest=manifest, samples=root / "samples.h5",
                   text_store=root / "text" / "minilm.zarr", video_store=root / "video_swin3d_t_clip.zarr",
                   checkpoint=root / "model.safetensors",
                   events=load_manifest(manifest, root=synth_dir, own_files=True),
                   data=load_cache(root / "samples.h5", root, **cache_sections(params)), model=model,
                   model_args=model_args, meta=meta, configs=cfg, params=params,
                   seconds=json.loads((root / "seconds.json").read_text()))


def shared_build(tmp_path_factory, name: str, build, load):
    """`build(folder)` once per test run: alone, into a fresh temporary folder; under pytest-xdist,
    the first worker to get here builds into a folder all workers share (under a file lock) and
    the others `load(folder)` what it built."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        return build(tmp_path_factory.mktemp(name))
    root = tmp_path_factory.getbasetemp().parent / name
    done = root.with_name(name + ".built")
    with FileLock(str(root) + ".lock"):
        if not done.exists():
            shutil.rmtree(root, ignore_errors=True)
            root.mkdir()
            built = build(root)
            done.touch()
            return built
    return load(root)


def _build_tiny_run(root: Path) -> TinyRun:
    run = build_tiny_run(root)
    (root / "seconds.json").write_text(json.dumps(run.seconds))
    return run


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory) -> TinyRun:
    """A tiny trained run (module docstring), built once per test run under a temporary folder."""
    return shared_build(tmp_path_factory, "tiny_run", _build_tiny_run, load_tiny_run)


@dataclass
class TinyProject:
    """The tiny DVC project of tests/test_pipeline.py (its `tiny_params()`), built once per session
    with real `dvc repro` in three commits: the stores (`dvc repro embed_text embed_video`, with
    the default DVC remote `shared` at ../remote, a folder beside the project), the decoder (`dvc
    repro train`), then every other stage (`dvc repro`). Read-only: a test works on a copy
    (`copy_to`)."""

    root: Path                 # the git + DVC project, its caches built and committed
    logs: dict                 # dvc's output per step: "stores", "train", "rest"
    commits: dict              # the commit after each step: "stores", "trained", "baseline"
    seconds: dict = field(default_factory=dict)  # build time per step

    def copy_to(self, dst: Path) -> Path:
        """A copy of the whole project (git history, DVC cache and run cache included) at `dst`."""
        import shutil

        shutil.copytree(self.root, dst, symlinks=True)
        return dst


def _build_tiny_project(root: Path) -> TinyProject:
    from test_pipeline import dvc, make_project, run, tiny_params

    proj = make_project(root, tiny_params())
    # The default remote is the folder `remote` beside the project: each copy pushes beside itself.
    run([dvc(), "remote", "add", "-d", "shared", "../remote"], proj)
    logs, commits, secs = {}, {}, {}
    for step, args, commit in (("stores", ["embed_text", "embed_video"], "stores"), ("train", ["train"], "trained"),
                               ("rest", [], "baseline")):
        t = time.perf_counter()
        logs[step] = run([dvc(), "repro", *args], proj)
        run(["git", "add", "-A"], proj)
        run(["git", "commit", "-qm", f"tiny project: {commit}"], proj)
        commits[commit] = run(["git", "rev-parse", "HEAD"], proj).strip()
        secs[step] = round(time.perf_counter() - t, 2)
    built = TinyProject(root=proj, logs=logs, commits=commits, seconds=secs)
    (root / "project.json").write_text(json.dumps(dataclasses.asdict(built), default=str))
    return built


def _load_tiny_project(root: Path) -> TinyProject:
    built = json.loads((root / "project.json").read_text())
    return TinyProject(**{**built, "root": Path(built["root"])})


@pytest.fixture(scope="session")
def tiny_project(tmp_path_factory) -> TinyProject:
    """The tiny DVC project (TinyProject), built once per test run under a temporary folder."""
    return shared_build(tmp_path_factory, "tiny_project", _build_tiny_project, _load_tiny_project)


def pytest_collection_modifyitems(config, items):
    """The slow end-to-end tests first, so that under pytest-xdist (`make test`: two workers, tests
    handed out one at a time) the longest start first: two that share `tiny_project` (the first
    builds it), then two that do not (the other worker runs them meanwhile), alternating; the
    own-project tests of test_pipeline.py (the longest) before the rest."""
    slow = [i for i in items if i.get_closest_marker("slow")]
    shared = sorted((i for i in slow if "tiny_project" in i.fixturenames), key=lambda i: "paper" not in i.name)
    own = sorted((i for i in slow if "tiny_project" not in i.fixturenames), key=lambda i: (i.path.name != "test_pipeline.py", "preset" not in i.name))
    first = []
    while shared or own:
        for group in (shared, own):
            first += group[:2]
            del group[:2]
    items[:] = first + [i for i in items if not i.get_closest_marker("slow")]
