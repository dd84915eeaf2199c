"""Streaming the cache from the store (cache.StreamedData) and parallel ablation seeds.

One module-scoped store: the tiny run's samples embedded again in shards of 8 rows (several
shards, so shard order, windows and read-ahead matter), beside a copy of its text store. The same
store is read in memory or streamed by choosing `cache.memory_budget_mb`.
"""

from __future__ import annotations

import dataclasses
import shutil
import threading

import numpy as np
import pytest
import torch

from affordtissue.config import cache_sections
from affordtissue.data.cache import (
    CachedData,
    StreamedData,
    cache_bytes,
    load_cache,
    predict_logits,
)
from affordtissue.data.stores import StoreDamaged

SHARD_ROWS = 8
STORE = "video_swin3d_t_clip.zarr"


@pytest.fixture(scope="module")
def sharded(tiny_run, tmp_path_factory):
    """A stores folder: the tiny run's samples embedded in shards of SHARD_ROWS rows + its text store."""
    from affordtissue.pipeline import embed

    root = tmp_path_factory.mktemp("sharded")
    shutil.copytree(tiny_run.text_store, root / "text" / tiny_run.text_store.name)
    embed.embed_video_store(tiny_run.samples, root / STORE, name="swin3d_t", weights="none", stages=[2, 3],
                            seed=0, context="clip", amp="bf16", batch_size=16, clip_cfg=tiny_run.configs["clip"],
                            shard_rows=SHARD_ROWS)
    return root


def params_with(budget_mb: float, window: int = 2, prefetch: int = 1, **over) -> dict:
    from conftest import tiny_params

    from affordtissue.config import apply_overrides

    return apply_overrides(tiny_params(), {"cache.memory_budget_mb": budget_mb, "cache.window_shards": window,
                                           "cache.prefetch_shards": prefetch, **over})


STREAM = 1e-6   # MB: nothing fits
MEMORY = 1e6


def load(tiny_run, stores, budget_mb, **kw):
    return load_cache(tiny_run.samples, stores, **cache_sections(params_with(budget_mb, **kw)))


def readers() -> list:
    return [t for t in threading.enumerate() if t.name == "affordtissue-shard-reader" and t.is_alive()]


def test_the_budget_picks_memory_or_streaming_at_the_cache_size(tiny_run, sharded):
    mem = load(tiny_run, sharded, MEMORY)
    assert isinstance(mem, CachedData) and not mem.streamed
    need = cache_bytes(len(mem.index), [f.shape[1:] for f in mem.feats], mem.target_size)
    assert need == sum(f.numel() * 4 for f in mem.feats) + mem.heatmaps.numel() * 4
    assert isinstance(load(tiny_run, sharded, need / 2**20), CachedData)         # exactly fits
    st = load(tiny_run, sharded, (need - 1) / 2**20)                             # one byte over
    assert isinstance(st, StreamedData) and st.streamed and st.index.heatmaps is None
    assert st.shard_rows == SHARD_ROWS and len(st.files[0]) == -(-len(st.index) // SHARD_ROWS) > 2
    assert st.feat_channels == mem.feat_channels and st.feat_grids == mem.feat_grids
    assert st.target_size == mem.target_size
    np.testing.assert_array_equal(st.index.sigmas, mem.index.sigmas)
    # the repository's default budget holds the default benchmark's cache in memory
    from conftest import repo_params

    from affordtissue.config import section

    default = cache_bytes(1248, [(384, 14, 14), (768, 7, 7)], (56, 56))
    assert default <= section(repo_params(), "cache").memory_budget_mb * 2**20


def test_streamed_batches_and_targets_are_the_in_memory_ones(tiny_run, sharded):
    mem, st = load(tiny_run, sharded, MEMORY), load(tiny_run, sharded, STREAM)
    rows = np.arange(len(mem.index))
    # per-batch heatmaps are the precomputed ones, bit for bit
    assert torch.equal(st.targets(rows), mem.heatmaps)
    order = np.random.default_rng(0).permutation(rows)  # any order, batches across shards
    for (fa, ta, ha), (fb, tb, hb) in zip(mem.batches(order, 5, "cpu"), st.batches(order, 5, "cpu"), strict=True):
        assert all(torch.equal(a, b) for a, b in zip(fa, fb)) and torch.equal(ta, tb) and torch.equal(ha, hb)
    assert not readers()


def test_streamed_evaluation_gives_the_in_memory_metrics(tiny_run, sharded):
    from affordtissue.config import section
    from affordtissue.data.regions import RegionRule
    from affordtissue.evaluation.scoring import evaluate_model

    rule = RegionRule.from_config(section(tiny_run.params, "eval"))
    mem, st = load(tiny_run, sharded, MEMORY), load(tiny_run, sharded, STREAM)
    for split in ("test", "train"):  # the tiny test split is 4 frames; train's view-0 rows span shards
        a = evaluate_model(tiny_run.model, mem, "cpu", rule, batch_size=8, split=split)
        b = evaluate_model(tiny_run.model, st, "cpu", rule, batch_size=8, split=split)
        assert a[0] == b[0] and a[1] == b[1]                  # summary and per-frame records
        np.testing.assert_array_equal(a[2], b[2])             # probabilities, bit for bit
        np.testing.assert_array_equal(a[3], b[3])
    assert len(set(a[3] // SHARD_ROWS)) > 2


def test_streamed_training_order_is_shard_windows_and_seeded(tiny_run, sharded):
    st = load(tiny_run, sharded, STREAM, window=2)
    rows = st.index.select("train", views=True)
    one = st.epoch_order(rows, torch.Generator().manual_seed(0))
    assert np.array_equal(one, st.epoch_order(rows, torch.Generator().manual_seed(0)))
    assert not np.array_equal(one, st.epoch_order(rows, torch.Generator().manual_seed(1)))
    assert sorted(one) == sorted(rows)
    # consecutive windows of the order hold the rows of at most `window` shards each
    shards = one // SHARD_ROWS
    seen, windows = [], []
    for s in shards:
        if s not in seen:
            seen.append(s)
    for i in range(0, len(seen), 2):
        windows.append(set(seen[i:i + 2]))
    pos = 0
    for w in windows:
        n = int(np.isin(shards, list(w)).sum())
        assert set(shards[pos:pos + n]) == w
        pos += n


def test_streamed_training_is_deterministic_and_learns(tiny_run, sharded):
    from affordtissue.pipeline.train import train_decoder

    cfg = tiny_run.configs
    train_cfg = dataclasses.replace(cfg["train"], epochs=6)

    def run():
        st = load(tiny_run, sharded, STREAM)
        model, _, hist = train_decoder(st, "adaln", cfg["model"], cfg["loss"], train_cfg, "cpu")
        return model.state_dict(), hist

    (s1, h1), (s2, h2) = run(), run()
    assert s1.keys() == s2.keys() and all(torch.equal(s1[k], s2[k]) for k in s1)
    assert [h["train_loss"] for h in h1] == [h["train_loss"] for h in h2]
    assert h1[-1]["train_loss"] < h1[0]["train_loss"]
    assert not readers()


def test_a_streamed_train_stage_writes_the_same_checkpoint_twice(tiny_run, sharded, tmp_path):
    import yaml

    from affordtissue.cli import main
    from affordtissue.model.checkpoint import read_metadata

    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(params_with(STREAM, **{"train.epochs": 2})))
    outs = [tmp_path / f"m{i}.safetensors" for i in (1, 2)]
    for out in outs:
        assert main(["train", "--params", str(params), "--samples", str(tiny_run.samples), "--stores", str(sharded),
                     "--out", str(out), "--live", ""]) == 0
    assert outs[0].read_bytes() == outs[1].read_bytes()
    assert read_metadata(outs[0])[1]["streamed"] == {"window_shards": 2, "shard_rows": SHARD_ROWS}


@pytest.mark.parametrize("how", ["flip", "truncate", "delete"])
def test_a_shard_damaged_while_streaming_is_named(tiny_run, sharded, tmp_path, how):
    from test_faults import _damage

    stores = tmp_path / "stores"
    shutil.copytree(sharded, stores)
    st = load(tiny_run, stores, STREAM, prefetch=1)
    rows = np.arange(len(st.index))
    rel = "stage3/c.2.0.0.0"  # rows 16..23
    _damage(stores / STORE / rel, how)
    got = []
    with pytest.raises(StoreDamaged, match=r"stage3 rows 16\.\.23: stage3/c\.2\.0\.0\.0 .*found while streaming") as err:
        for batch in st.batches(rows, 4, "cpu"):
            got.append(batch)
    assert len(got) == 4          # the rows before the damaged shard were served
    assert [d.file for d in err.value.damage] == [rel]
    assert not readers()          # the reader thread stopped


def test_a_shard_touched_but_unchanged_still_streams(tiny_run, sharded, tmp_path):
    import os

    stores = tmp_path / "stores"
    shutil.copytree(sharded, stores)
    st = load(tiny_run, stores, STREAM)
    f = stores / STORE / "stage2/c.1.0.0.0"
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**9))  # re-hashed: same bytes
    rows = np.arange(len(st.index))
    assert torch.equal(torch.cat([b[0][0] for b in st.batches(rows, 8, "cpu")]),
                       load(tiny_run, stores, MEMORY).feats[0])


def test_a_shard_damaged_before_opening_is_refused_in_either_mode(tiny_run, sharded, tmp_path):
    from test_faults import _damage

    stores = tmp_path / "stores"
    shutil.copytree(sharded, stores)
    _damage(stores / STORE / "stage2/c.1.0.0.0", "flip")
    for budget in (MEMORY, STREAM):
        with pytest.raises(StoreDamaged, match=r"stage2 rows 8\.\.15: stage2/c\.1\.0\.0\.0 has changed"):
            load(tiny_run, stores, budget)


def test_predict_logits_is_the_same_streamed(tiny_run, sharded):
    mem, st = load(tiny_run, sharded, MEMORY), load(tiny_run, sharded, STREAM)
    rows = mem.index.select("val", views=False)
    assert torch.equal(predict_logits(tiny_run.model, mem, rows, "cpu", 4),
                       predict_logits(tiny_run.model, st, rows, "cpu", 4))


# ---- parallel ablation seeds ----

def test_seed_devices_spread_over_cuda_and_pin_explicit_ones():
    from affordtissue.io.cores import threads_per_process
    from affordtissue.io.distributed import seed_devices

    assert seed_devices("cuda", 5, 2) == ["cuda:0", "cuda:1", "cuda:0", "cuda:1", "cuda:0"]
    assert seed_devices("cuda:1", 3, 2) == ["cuda:1"] * 3
    assert seed_devices("cuda", 2, 1) == ["cuda"] * 2
    assert seed_devices("cpu", 2, 4) == ["cpu"] * 2
    assert threads_per_process(2, 16, env={}) == 8 and threads_per_process(3, 2, env={}) == 1


def test_usable_cores_follow_the_cgroup_quota(tmp_path):
    import os

    from affordtissue.io.cores import usable_cores

    affinity = len(os.sched_getaffinity(0))
    assert usable_cores(tmp_path) == affinity  # no cgroup files: the affinity mask
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert usable_cores(tmp_path) == affinity
    (tmp_path / "cpu.max").write_text("50000 100000\n")  # half a CPU: one thread
    assert usable_cores(tmp_path) == 1
    (tmp_path / "cpu.max").unlink()
    (tmp_path / "cpu").mkdir()
    (tmp_path / "cpu" / "cpu.cfs_quota_us").write_text("-1\n")
    (tmp_path / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    assert usable_cores(tmp_path) == affinity
    (tmp_path / "cpu" / "cpu.cfs_quota_us").write_text("100000\n")
    assert usable_cores(tmp_path) == 1


def test_a_command_runs_on_the_usable_cores_unless_told_otherwise(tmp_path):
    """The CLI sets torch's threads from process_threads: the usable cores, $AFFORDTISSUE_THREADS
    over them, and torch's own count left alone when $OMP_NUM_THREADS set it."""
    import os
    import subprocess
    import sys

    from affordtissue.io.cores import process_threads, usable_cores

    assert process_threads({}) == usable_cores()
    assert process_threads({"AFFORDTISSUE_THREADS": "3", "OMP_NUM_THREADS": "1"}) == 3
    assert process_threads({"OMP_NUM_THREADS": "1"}) is None
    # Through the CLI: a command module that imports torch runs with the threads asked for.
    (tmp_path / "probe_cmd.py").write_text(
        "import torch\n\ndef add_arguments(p):\n    pass\n\n"
        "def run(args):\n    print('threads', torch.get_num_threads())\n")
    script = ("import sys, probe_cmd, affordtissue.cli as c; sys.modules['affordtissue.pipeline.probe_cmd'] = probe_cmd; "
              "c.COMMANDS['probe'] = ('probe_cmd', ''); c.main(['probe'])")
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "AFFORDTISSUE_THREADS")}
    env["PYTHONPATH"] = os.pathsep.join([str(tmp_path), env.get("PYTHONPATH", "")])
    for extra, want in (({"AFFORDTISSUE_THREADS": "1"}, 1), ({"OMP_NUM_THREADS": "1"}, 1), ({}, usable_cores())):
        out = subprocess.run([sys.executable, "-c", script], env={**env, **extra}, capture_output=True,
                             text=True, timeout=120, check=True).stdout
        assert f"threads {want}" in out, (extra, out)


def test_openmp_threads_sleep_when_they_wait_unless_the_user_says_otherwise():
    """The package sets OMP_WAIT_POLICY=PASSIVE on import, before torch loads OpenMP: libgomp
    (OMP_DISPLAY_ENV=VERBOSE prints what it read) then spins 0 times at a barrier instead of
    300,000, in every process that imports affordtissue before torch (the CLI, the stages); a
    wait policy or spin count the user set is kept."""
    import os
    import subprocess
    import sys

    from affordtissue import passive_openmp

    env = {}
    assert passive_openmp(env) and env == {"OMP_WAIT_POLICY": "PASSIVE"}
    for given in ({"OMP_WAIT_POLICY": "ACTIVE"}, {"GOMP_SPINCOUNT": "1000"}):
        env = dict(given)
        assert not passive_openmp(env) and env == given
    base = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    base["OMP_DISPLAY_ENV"] = "VERBOSE"
    for code, extra, spins in (("import affordtissue, torch", {}, "0"), ("import torch", {}, "300000"),
                               ("import affordtissue.cli, torch", {"GOMP_SPINCOUNT": "1000"}, "1000"),
                               ("import affordtissue, torch", {"OMP_WAIT_POLICY": "ACTIVE"}, "30000000000")):
        err = subprocess.run([sys.executable, "-c", code], env={**base, **extra}, capture_output=True, text=True,
                             timeout=120, check=True).stderr
        assert f"GOMP_SPINCOUNT = '{spins}'" in err, (code, extra, err[-2000:])


def test_ablation_seeds_in_two_workers_equal_the_serial_run(tiny_run, sharded):
    """Bit for bit at the workers' thread count; at another thread count (the serial stage's
    default) oneDNN may sum in another order on some CPUs, so equal to float rounding there."""
    import torch

    from affordtissue.io.cores import threads_per_process
    from affordtissue.pipeline.ablate import run_seeds

    params = params_with(MEMORY, **{"train.epochs": 2, "ablations.seeds": [0, 1]})
    serial_default = run_seeds(params, "full", [0, 1], str(tiny_run.samples), str(sharded), workers=1)
    threads = torch.get_num_threads()
    torch.set_num_threads(threads_per_process(2))
    try:
        serial = run_seeds(params, "full", [0, 1], str(tiny_run.samples), str(sharded), workers=1)
    finally:
        torch.set_num_threads(threads)
    parallel = run_seeds(params, "full", [0, 1], str(tiny_run.samples), str(sharded), workers=2)
    for doc in (*serial.values(), *parallel.values(), *serial_default.values()):
        doc["run"].pop("train_s")  # wall time
    assert list(parallel) == ["0", "1"] and parallel == serial
    assert serial["0"]["overall"] != serial["1"]["overall"]
    # Each seed's document keeps its per-frame PCK@0.1 and ASSD, the same frames for every seed.
    frames = serial["0"]["frames"]
    assert list(frames[0]) == ["sample_id", "event_id", "pck@0.1", "assd"] and len(frames) == serial["0"]["overall"]["n"]
    assert [f["sample_id"] for f in frames] == [f["sample_id"] for f in serial["1"]["frames"]]
    assert np.mean([f["pck@0.1"] for f in frames]) == pytest.approx(serial["0"]["overall"]["pck@0.1"], abs=1e-6)
    for s in ("0", "1"):
        a, b = serial_default[s]["overall"], parallel[s]["overall"]
        assert a.keys() == b.keys() and all(abs(a[k] - b[k]) <= 1e-4 * max(1.0, abs(a[k])) for k in a), (a, b)


def test_release_freed_returns_heap_to_the_os_on_glibc():
    """heap.release_freed (called per embedded block and per dropped shard) finds malloc_trim on
    glibc and gives back the pages of a freed allocation glibc would otherwise keep."""
    import platform

    from affordtissue.io import heap

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("malloc_trim is glibc's")
    assert heap._malloc_trim() is not None

    def rss_kib() -> int:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))

    # Many small buffers (below the mmap threshold, so they live in the arena), touched, then
    # freed but one in 64: the arena stays fragmented and glibc keeps the freed pages.
    bufs = [bytearray(b"x" * 60_000) for _ in range(4_000)]
    keep = bufs[::64]
    del bufs
    before = rss_kib()
    heap.release_freed()
    after = rss_kib()
    assert before - after > 50_000, (before, after)  # KiB: most of the ~240 MB freed went back
    del keep
