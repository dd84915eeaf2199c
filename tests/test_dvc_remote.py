"""Embed once, train anywhere: the "Sharing stores" recipe of docs/pipeline.md on real DVC.

Two git clones of a tiny project and a local-folder DVC remote. Clone 1 (the machine with the
videos and the encoders) builds the stores, commits dvc.lock and pushes, then trains. Clone 2,
at the commit that holds the stores, pulls exactly what `train` reads (the decoded samples, the
text store, the video store) and trains with `dvc repro --allow-missing train`: nothing upstream
runs, and its checkpoint is clone 1's byte for byte. Also: a pulled store missing a shard is
refused by train, naming the store; nothing in the stores, dvc.lock or the checkpoint names the
folders, host or user that made them; `dvc artifacts get` fetches the decoder through the remote
and `affordtissue predict` runs on what it fetched.
"""

from __future__ import annotations

import getpass
import json
import os
import platform
import re
import socket
import subprocess
import sys
from pathlib import Path

import h5py
import pytest
import yaml
from test_pipeline import SUBPROCESS_TIMEOUT_S, dvc, ran_stages, run

VIDEO_STORE = "data/embeddings/video_efficientnet_lite0_clip.zarr"
# What the train stage reads that a stage writes (dvc.yaml, train's deps), for the tiny params.
TRAIN_INPUTS = ("data/decoded/samples.h5", "data/embeddings/text/minilm.zarr", VIDEO_STORE)
UPSTREAM = {"synthesize", "import", "decode", "embed_text", "embed_video@efficientnet_lite0_clip"}
# Every stage downstream of the stores in the tiny project (one video store, two ablation variants).
DOWNSTREAM = {"train", "evaluate", "monitor", "baselines", "ablate@full", "ablate@no_tool", "report"}
CHECKPOINT = "models/full/model.safetensors"


def _fails(cmd, cwd) -> str:
    """Run `cmd` expecting it to fail; its output."""
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}", OMP_NUM_THREADS="2")
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S)
    assert out.returncode != 0, f"{cmd} succeeded:\n{out.stdout[-2000:]}\n{out.stderr[-2000:]}"
    return out.stdout + out.stderr


def _git(args, cwd) -> str:
    return run(["git", *args], cwd).strip()


# ---- what ties a file to the machine that made it -------------------------------------------


def machine_marks(*folders: Path) -> dict:
    """The strings that name this machine: the folders (as given and resolved), the home folder,
    the user name and the host names."""
    paths = sorted({str(p) for f in folders for p in (f, f.resolve())} | {str(Path.home())} - {"/", ""})
    names = sorted({getpass.getuser(), socket.gethostname(), socket.getfqdn(), platform.node()} - {""})
    return {"paths": paths, "names": names}


def _strings(node, where=""):
    """(where, kind, text) for every mapping key and string value of a JSON/YAML document; a
    string holding a JSON object or list (HDF5 attributes do) is walked as a document."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield f"{where}.{k}" if where else str(k), "key", str(k)
            yield from _strings(v, f"{where}.{k}" if where else str(k))
    elif isinstance(node, (list, tuple)):
        for i, v in enumerate(node):
            yield from _strings(v, f"{where}[{i}]")
    elif isinstance(node, bytes):
        yield from _strings(node.decode("utf-8", "replace"), where)
    elif isinstance(node, str):
        if node.lstrip()[:1] in ("{", "["):
            try:
                yield from _strings(json.loads(node), where)
                return
            except ValueError:
                pass
        yield where, "value", node


ABSOLUTE = re.compile(r"(?:^|[\s=:'\"(,])(?:/[A-Za-z._~]|~/|[A-Za-z]:[\\/])")


def leaks(name: str, text: str, doc, marks: dict) -> list[str]:
    """Where `text` (a file's raw text) or `doc` (its parsed form) names the machine: one of its
    folders anywhere, an absolute path in a key or value, the user or a host name as a word of a
    value (keys are the format's own names: `data.root` is no user called root)."""
    found = [f"{name}: contains {p!r}" for p in marks["paths"] if p in text]
    for where, kind, s in _strings(doc):
        if ABSOLUTE.search(s):
            found.append(f"{name}: {where}: absolute path in {kind} {s[:120]!r}")
        if kind == "value":
            found += [f"{name}: {where}: names {n!r} in {s[:120]!r}" for n in marks["names"]
                      if re.search(rf"(?<![\w-]){re.escape(n)}(?![\w-])", s)]
    return found


def store_leaks(proj: Path, marks: dict) -> list[str]:
    """leaks() over what a pulled project's stores, dvc.lock and checkpoint record: every JSON
    file of the Zarr stores (attributes, record files), the HDF5 samples' attributes, dvc.lock
    and the checkpoint's metadata."""
    from affordtissue.model.checkpoint import read_metadata

    found = []
    for f in sorted((proj / "data/embeddings").rglob("*.json")):
        text = f.read_text()
        found += leaks(str(f.relative_to(proj)), text, json.loads(text), marks)
    samples = proj / "data/decoded/samples.h5"
    if samples.exists():
        with h5py.File(samples, "r") as h:
            attrs = {k: (v.decode() if isinstance(v, bytes) else str(v)) for k, v in h.attrs.items()}
        found += leaks("samples.h5 attributes", json.dumps(attrs), attrs, marks)
    lock = (proj / "dvc.lock").read_text()
    found += leaks("dvc.lock", lock, yaml.safe_load(lock), marks)
    if (proj / CHECKPOINT).exists():
        model_args, meta = read_metadata(proj / CHECKPOINT)
        doc = {"model_args": model_args, "meta": meta}
        found += leaks(f"{CHECKPOINT} metadata", json.dumps(doc), doc, marks)
    return found


def test_the_leak_scan_finds_folders_absolute_paths_users_and_hosts(tmp_path):
    marks = machine_marks(tmp_path)
    user, host = getpass.getuser(), socket.gethostname()
    doc = {"weights": str(tmp_path / "w.pth"), "attrs": json.dumps({"by": f"{user}@{host}"}),
           "/opt/x": 1, "preprocessing": "float /255", "root": "data/synthetic", "data.root": "data/x"}
    found = leaks("doc", json.dumps(doc), doc, marks)
    assert any(str(tmp_path) in f for f in found) and any("'/opt/x'" in f for f in found)
    assert any(f"names {user!r}" in f for f in found) and any(f"names {host!r}" in f for f in found)
    clean = {"root": "data/synthetic", "data.root": "data/x", "preprocessing": "float /255, mean [0.4]",
             "sha256": {"stage2/c.0.0.0.0": "ab12"}, "videos": json.dumps({"videos/a.mp4": {"frames": 3}})}
    assert leaks("clean", json.dumps(clean), clean, marks) == []


# ---- the recipe ------------------------------------------------------------------------------


@pytest.mark.slow
def test_stores_pushed_once_train_on_another_clone_and_fetch_the_decoder(tiny_project, tmp_path):
    remote = tmp_path / "remote"
    # Clone 1 (the machine with the videos): a copy of conftest's tiny project, which set the
    # default remote (../remote: tmp_path/remote here), built the stores (`dvc repro embed_text
    # embed_video`) and committed them, then trained (`dvc repro train`, the reference
    # checkpoint) and committed, then ran the rest and committed.
    one = tiny_project.copy_to(tmp_path / "proj")
    assert ran_stages(tiny_project.logs["stores"]) == UPSTREAM, tiny_project.logs["stores"][-2000:]
    assert ran_stages(tiny_project.logs["train"]) == {"train"}
    stores_commit = tiny_project.commits["stores"]
    assert _git(["rev-parse", "HEAD~2"], one) == stores_commit
    # Pushed and tagged.
    _git(["tag", "-a", "decoder@v1.0.0", "-m", "the tiny decoder", tiny_project.commits["trained"]], one)
    run([dvc(), "push"], one)
    assert (remote / "files").is_dir()

    # Clone 2, at the stores commit: pull exactly what train reads, nothing else.
    two = tmp_path / "clone2"
    _git(["clone", "-q", str(one), str(two)], tmp_path)
    _git(["checkout", "-q", stores_commit], two)
    run([dvc(), "pull", *TRAIN_INPUTS], two)
    for path in TRAIN_INPUTS:
        assert (two / path).exists(), path
    assert not (two / "data/synthetic").exists() and not (two / CHECKPOINT).exists()

    # `dvc status` before training: the stores are current (no embed stage is named); the
    # stages named are those downstream of them, and upstream only synthesize, import and decode
    # for the videos left on clone 1, which is the change `--allow-missing` skips.
    status = json.loads(run([dvc(), "status", "--json"], two))
    # veers (the monitor's veering clips, which the monitor stage reads) had not run at the stores commit
    assert set(status) - UPSTREAM - {"veers"} == DOWNSTREAM, status
    assert status["synthesize"] == [{"changed outs": {"data/synthetic": "not in cache"}}], status["synthesize"]
    assert status["import"] == [{"changed deps": {"data/synthetic": "deleted", "data/synthetic/index.csv": "deleted"}},
                                {"changed outs": {"data/imported": "not in cache"}}], status["import"]
    assert status["decode"] == [{"changed deps": {"data/synthetic": "deleted",
                                                  "data/imported": "deleted"}}], status["decode"]
    assert not set(status) & {"embed_text", "embed_video@efficientnet_lite0_clip"}

    log = run([dvc(), "repro", "--allow-missing", "train"], two)
    assert ran_stages(log) == {"train"}, log[-3000:]
    for stage in UPSTREAM:
        assert f"Stage '{stage}' didn't change, skipping" in log, log[-3000:]
    assert not (two / "data/synthetic").exists()  # no video was fetched or decoded
    assert (two / CHECKPOINT).read_bytes() == (one / CHECKPOINT).read_bytes()
    lock_one, lock_two = (yaml.safe_load((p / "dvc.lock").read_text())["stages"]["train"] for p in (one, two))
    assert lock_two["deps"] == lock_one["deps"] and lock_two["params"] == lock_one["params"]
    ckpt_one, ckpt_two = ([o for o in lock["outs"] if o["path"] == CHECKPOINT] for lock in (lock_one, lock_two))
    assert ckpt_two == ckpt_one and len(ckpt_one) == 1

    # Nothing the stores, dvc.lock or the checkpoint record ties them to the machine or folders.
    marks = machine_marks(tmp_path, one, two, remote, tiny_project.root.parent)  # and where it was built
    assert not list((one / "data/embeddings").rglob("*.partial*")), "a store's build records were left"
    found = store_leaks(one, marks) + store_leaks(two, marks)
    assert not found, "\n".join(found)

    # `dvc artifacts get` through the remote (clone 1's cache set aside): the checkpoint's bytes,
    # and `predict` runs on the fetched file alone (its metadata names the encoders).
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (one / ".dvc/cache").rename(tmp_path / "cache.aside")
    try:
        url = run([dvc(), "artifacts", "get", "--show-url", str(one), "decoder"], elsewhere).strip()
        assert url.startswith(str(remote)), url
        run([dvc(), "artifacts", "get", str(one), "decoder", "--rev", "v1.0.0", "-o", "decoder.safetensors"], elsewhere)
    finally:
        (tmp_path / "cache.aside").rename(one / ".dvc/cache")
    fetched = elsewhere / "decoder.safetensors"
    assert fetched.read_bytes() == (one / CHECKPOINT).read_bytes()
    out = elsewhere / "pred"
    run([str(Path(sys.executable).with_name("affordtissue")), "predict", "--checkpoint", str(fetched),
         "--video", str(one / "data/synthetic/videos/case000_e00.mp4"), "--tool", "hook", "--action", "dissect",
         "--frames", "20", "31", "--overlay", "none", "--device", "cpu", "--out", str(out)], elsewhere)
    regions = json.loads((out / "regions.json").read_text())
    assert [f["frame"] for f in regions["frames"]] == [20, 31]

    # A pulled store with one shard file removed: DVC sees the output changed, and train,
    # run alone on it, refuses it, naming the store.
    shard = next(p for p in sorted((two / VIDEO_STORE).glob("stage*/c*")) if p.is_file())
    shard.unlink()
    assert "embed_video@efficientnet_lite0_clip" in json.loads(run([dvc(), "status", "--json", "embed_video@efficientnet_lite0_clip"], two))
    refused = _fails([dvc(), "repro", "--single-item", "train"], two)
    assert "affordtissue train: error:" in refused and f"{VIDEO_STORE} is damaged" in refused, refused[-3000:]
    assert shard.relative_to(two / VIDEO_STORE).as_posix() in refused, refused[-3000:]
