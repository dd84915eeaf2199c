"""DVC's run cache leaves out of its key every value named `size` or `nfiles`, at any depth, params
included (dvc/stage/cache.py, `_get_cache_hash`): a params key of that name would let `dvc repro`
restore the outputs of a run made with another value. No params key may have those names."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import h5py
import pytest
import yaml
from test_pipeline import ROOT, tiny_params

RUN_CACHE_IGNORED = {"size", "nfiles"}


def _keys(node, where=""):
    """Every mapping key of a YAML document, dotted keys split, with its dotted path."""
    if isinstance(node, dict):
        for k, v in node.items():
            path = f"{where}.{k}" if where else str(k)
            for part in str(k).split("."):
                yield part, path
            yield from _keys(v, path)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _keys(v, f"{where}[{i}]")


@pytest.mark.parametrize("file", ["params.yaml", *sorted(f"presets/{p.name}" for p in (ROOT / "presets").glob("*.yaml"))])
def test_no_params_key_is_one_the_dvc_run_cache_ignores(file):
    doc = yaml.safe_load((ROOT / file).read_text())
    bad = sorted({path for part, path in _keys(doc) if part in RUN_CACHE_IGNORED})
    assert not bad, f"{file}: keys {bad} are left out of DVC's run-cache key; name them otherwise"


def test_the_key_scan_finds_a_nested_size():
    assert {"a.size", "b.c.nfiles"} <= {p for part, p in _keys({"a": {"size": 1}, "b.c.nfiles": 2}) if part in RUN_CACHE_IGNORED}


def _dvc(args, cwd, timeout=900) -> str:
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}", OMP_NUM_THREADS="2")
    out = subprocess.run([str(Path(sys.executable).with_name("dvc")), *args], cwd=cwd, env=env,
                         capture_output=True, text=True, timeout=timeout, check=False)
    assert out.returncode == 0, f"dvc {args} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out.stdout + out.stderr


@pytest.mark.slow
def test_changing_clip_px_reruns_its_stages_instead_of_restoring_them(tiny_project, tmp_path):
    """Also the README's way back after a failed `dvc repro` (a diverging train stage). On a copy
    of the tiny project (tiny_params(), every stage run and committed)."""
    params = tiny_params()
    proj = tiny_project.copy_to(tmp_path / "proj")
    assert yaml.safe_load((proj / "params.yaml").read_text()) == params
    assert "Data and pipelines are up to date" in _dvc(["status", "evaluate"], proj)
    kept = {f: (proj / f).read_bytes() for f in ("models/full/model.safetensors", "dvclive/train/metrics.json")}

    # A failed repro: DVC removes train's outputs first; the README's commands bring them back.
    diverging = {**params, "train": {**params["train"], "lr": 1e30}}
    (proj / "params.yaml").write_text(yaml.safe_dump(diverging, sort_keys=False))
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}", OMP_NUM_THREADS="2")
    failed = subprocess.run([str(Path(sys.executable).with_name("dvc")), "repro", "evaluate"], cwd=proj, env=env,
                            capture_output=True, text=True, timeout=900, check=False)
    assert failed.returncode != 0 and "training stopped at epoch 1" in failed.stdout + failed.stderr
    assert not any((proj / f).exists() for f in kept)
    subprocess.run(["git", "checkout", "--", "params.yaml"], cwd=proj, check=True, timeout=60)
    _dvc(["checkout", "train"], proj)
    subprocess.run(["git", "checkout", "--", "metrics/", "dvclive/"], cwd=proj, check=True, timeout=60)
    assert {f: (proj / f).read_bytes() for f in kept} == kept
    assert "Data and pipelines are up to date" in _dvc(["status", "evaluate"], proj)

    # clip.px [32, 32] -> [48, 48]: a 3x3 efficientnet_lite0 stage-3 grid, 24x24 heatmaps at model.patch 8
    # (decode and embed_video read clip, not targets).
    params["clip"]["px"], params["targets"]["px"] = [48, 48], [24, 24]
    (proj / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    log = _dvc(["repro", "evaluate"], proj)
    ran = set(re.findall(r"Running stage '([^']+)'", log))
    restored = set(re.findall(r"Stage '([^']+)' is cached - skipping run", log))
    assert {"decode", "embed_video@efficientnet_lite0_clip", "train", "evaluate"} <= ran, log[-3000:]
    assert not restored & {"decode", "embed_video@efficientnet_lite0_clip", "train", "evaluate"}, log[-3000:]
    with h5py.File(proj / "data/decoded/samples.h5", "r") as f:
        assert json.loads(f.attrs["params"])["clip"]["px"] == [48, 48]
        assert f["frames"].shape[1:3] == (48, 48)


def test_samples_and_checkpoints_recorded_with_clip_size_are_refused():
    from types import SimpleNamespace

    from affordtissue.config import cache_sections, load_params
    from affordtissue.data.cache import check_samples_params
    from affordtissue.data.stores import StoreMismatch
    from affordtissue.model.checkpoint import CheckpointMismatch, clip_of_meta

    old_clip = {"frames": 8, "stride": 6, "size": [112, 112]}
    with pytest.raises(CheckpointMismatch, match="without px .*re-run the train stage"):
        clip_of_meta({"samples": {"clip": old_clip}})
    index = SimpleNamespace(path="samples.h5", attrs={"params": {"clip": old_clip}})
    with pytest.raises(StoreMismatch, match=r"re-run the decode stage.*\n  clip\.px: not stored, expected \[112, 112\]"):
        check_samples_params(index, cache_sections(load_params(ROOT / "params.yaml"))["decoded"])
