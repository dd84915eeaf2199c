"""Distributed embedding (`torchrun`): ranks share the blocks of one video store and end with the
bytes of a one-process build; kills, a full disk, a dead rank and a change of world size.

The torchrun runs are subprocesses (`python -m torch.distributed.run --standalone`, 2 CPU ranks
on gloo) of a small driver that calls embed.embed_video_store, so the store can have several
blocks (shards of 3 rows: blocks of rows 0..2, 3..5, 6..7; batches of 2 laid out from each block's
first row). Every process runs one CPU thread (AFFORDTISSUE_THREADS=1, and the in-process
builds set torch's threads to 1): docs/pipeline.md says what was found about thread counts.
"""

from __future__ import annotations

import errno
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from conftest import repo_params
from test_embed import _files, write_decoded

import affordtissue
from affordtissue.config import (
    ClipConfig,
    ConfigError,
    apply_overrides,
    section,
    validate,
)
from affordtissue.data.stores import (
    StoreIncomplete,
    StoreWriteFailed,
    open_video_store,
    partial_path,
    read_attrs,
    read_block_records,
    records_path,
)
from affordtissue.encoders.video import VideoEncoder
from affordtissue.io import distributed
from affordtissue.pipeline import embed

torch.set_num_threads(1)
CLIP = ClipConfig(frames=4, stride=2, px=(32, 32))
N = 8
SWIN = dict(name="swin3d_t", weights="none", stages=[1, 2], seed=0, context="clip", batch_size=2,
            amp="none", clip_cfg=CLIP, device="cpu", shard_rows=3)
SRC = Path(affordtissue.__file__).resolve().parents[1]
ROOT = Path(__file__).resolve().parents[1]

DRIVER = '''
import argparse, logging, os, sys, time
from affordtissue.io import distributed
from affordtissue.pipeline import embed
from affordtissue.config import ClipConfig
from affordtissue.encoders.video import VideoEncoder

p = argparse.ArgumentParser()
p.add_argument("samples")
p.add_argument("out")
p.add_argument("--slow", type=float, default=0.0)   # seconds of sleep per encoder batch
p.add_argument("--die-rank", type=int, default=-1)  # this rank fails on its first batch
args = p.parse_args()
rank = int(os.environ.get("RANK", "0"))
logging.basicConfig(level=logging.INFO if rank == 0 else logging.WARNING, format="%(name)s %(message)s")
real, calls = VideoEncoder.embed, []

def embed_batch(self, clips, context="clip"):
    calls.append(len(clips))
    if len(calls) > 1:  # after the shape probe
        if rank == args.die_rank:
            raise RuntimeError(f"rank {rank} died (test)")
        time.sleep(args.slow)
    return real(self, clips, context)

VideoEncoder.embed = embed_batch
embed.embed_video_store(args.samples, args.out, name="swin3d_t", weights="none", stages=[1, 2], seed=0,
                        context="clip", batch_size=2, amp="none", clip_cfg=ClipConfig(frames=4, stride=2,
                        px=(32, 32)), device="cpu", shard_rows=3)
print(f"rank {rank}: embedded batches of {calls[1:]}")
'''


def _env() -> dict:
    env = dict(os.environ, AFFORDTISSUE_THREADS="1", OMP_NUM_THREADS="1", AFFORDTISSUE_OFFLINE="1",
               HF_HUB_OFFLINE="1")
    env["PYTHONPATH"] = os.pathsep.join([str(SRC), str(ROOT / "tests"), env.get("PYTHONPATH", "")])
    return env


def torchrun(nproc: int, *argv) -> list[str]:
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(nproc),
            *map(str, argv)]


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    return write_decoded(tmp_path_factory.mktemp("dist_decoded") / "samples.h5", n=N)


@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    path = tmp_path_factory.mktemp("driver") / "embed_driver.py"
    path.write_text(DRIVER)
    return path


@pytest.fixture(scope="module")
def clean(samples, tmp_path_factory):
    """The one-process build, one thread."""
    out = tmp_path_factory.mktemp("dist_clean") / "video.zarr"
    embed.embed_video_store(samples, out, **SWIN)
    return out


def _run(cmd, timeout=240) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def _descendants(pid: int) -> list[int]:
    """Every process below `pid` (Linux /proc): torchrun starts its workers in sessions of their own."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def _kill_after_first_record(cmd, work: Path, timeout: float = 180) -> None:
    """Start `cmd` (torchrun) in a session of its own, SIGKILL it and all its workers as soon as the
    first block record appears in the sidecar folder of the store being built at `work`."""
    log = work.with_name(work.name + ".log")
    with open(log, "w") as err:
        proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=err, cwd=ROOT,
                                start_new_session=True)
    deadline = time.monotonic() + timeout
    try:
        while not any(records_path(work).glob("block-*.json")):
            assert proc.poll() is None, f"the run ended before it was killed:\n{log.read_text()[-3000:]}"
            assert time.monotonic() < deadline, "no block record appeared"
            time.sleep(0.02)
    finally:
        pids = [proc.pid, *_descendants(proc.pid)]
        for pid in pids:
            for kill in (os.killpg, os.kill):
                try:
                    kill(pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
        proc.wait(timeout=30)
        _wait_gone(pids[1:])  # a kill is delivered later: a worker may hold the store's lock a moment


def _wait_gone(pids, timeout: float = 30) -> None:
    """Wait until every thread of every process of `pids` has exited: a killed process's leader
    shows as a zombie while its other threads still exit, and its files (the store's lock) close
    only with the last thread."""
    deadline = time.monotonic() + timeout
    for pid in pids:
        while True:
            states = []
            for stat in Path(f"/proc/{pid}/task").glob("*/stat"):
                try:
                    states.append(stat.read_text().rsplit(")", 1)[1].split()[0])
                except OSError:
                    pass
            if all(s in ("Z", "X") for s in states):
                break
            assert time.monotonic() < deadline, f"process {pid} still runs {timeout} s after SIGKILL: {states}"
            time.sleep(0.02)


@pytest.mark.slow
def test_two_ranks_write_the_bytes_of_one_process(samples, clean, driver, tmp_path):
    out = tmp_path / "video.zarr"
    res = _run(torchrun(2, driver, samples, out))
    assert res.returncode == 0, res.stderr[-4000:]
    assert _files(out) == _files(clean)  # every file, the group zarr.json included
    assert not partial_path(out).exists() and not records_path(partial_path(out)).exists()
    # rank 0 took blocks 0 and 2 (3 + 2 rows: batches 2+1 and 2), rank 1 block 1 (2+1)
    assert "rank 0: embedded batches of [2, 1, 2]" in res.stdout and "rank 1: embedded batches of [2, 1]" in res.stdout
    assert "2 ranks embed 3 blocks" in res.stderr and "clips/s, 2 ranks)" in res.stderr, res.stderr[-3000:]
    assert res.stderr.count("complete: 8 clips embedded") == 1  # rank 0 alone reports
    open_video_store(out)


@pytest.mark.slow
def test_a_killed_two_rank_run_resumes_with_one_rank(samples, clean, driver, tmp_path, caplog):
    out = tmp_path / "video.zarr"
    work = partial_path(out)
    _kill_after_first_record(torchrun(2, driver, samples, out, "--slow", 1.0), work)
    assert not out.exists() and work.exists()
    kept = read_block_records(records_path(work))
    assert kept and all(rec["world"] == 2 for rec in kept.values())
    with pytest.raises(StoreIncomplete):
        open_video_store(work)
    with caplog.at_level(logging.INFO, logger="affordtissue"):
        embed.embed_video_store(samples, out, **SWIN)
    assert "written by a run of 2 rank(s); this run has 1" in caplog.text
    assert _files(out) == _files(clean)
    assert not records_path(work).exists()


@pytest.mark.slow
def test_a_one_process_partial_store_resumes_under_two_ranks(samples, clean, driver, tmp_path, monkeypatch):
    out = tmp_path / "video.zarr"
    real, calls = VideoEncoder.embed, []

    def dying(self, clips, context="clip"):
        calls.append(len(clips))
        if len(calls) == 4:  # the shape probe, block 0 (2 + 1 rows, stored), then block 1 dies
            raise KeyboardInterrupt("killed")
        return real(self, clips, context)

    monkeypatch.setattr(VideoEncoder, "embed", dying)
    with pytest.raises(KeyboardInterrupt):
        embed.embed_video_store(samples, out, **SWIN)
    assert sorted(read_block_records(records_path(partial_path(out)))) == [0]
    res = _run(torchrun(2, driver, samples, out))
    assert res.returncode == 0, res.stderr[-4000:]
    assert "resuming, 3/8 rows already written" in res.stderr
    assert "written by a run of 1 rank(s); this run has 2" in res.stderr
    # blocks 1 and 2 left: one each
    assert "rank 0: embedded batches of [2, 1]" in res.stdout and "rank 1: embedded batches of [2]" in res.stdout
    assert _files(out) == _files(clean)


@pytest.mark.slow
def test_a_rank_that_dies_fails_the_job_and_claims_nothing(samples, driver, tmp_path):
    out = tmp_path / "video.zarr"
    res = _run(torchrun(2, driver, samples, out, "--die-rank", 1))
    assert res.returncode != 0
    assert "rank 1 died (test)" in res.stderr, res.stderr[-4000:]
    assert "rank 1 failed: RuntimeError: rank 1 died (test)" in res.stderr  # what rank 0 says
    assert "nothing was marked complete" in res.stderr and "re-run embed-video to resume" in res.stderr
    assert not out.exists()
    attrs = read_attrs(partial_path(out))
    assert attrs is not None and attrs["complete"] is False
    assert 1 not in read_block_records(records_path(partial_path(out)))


def test_a_full_disk_is_a_named_error_and_the_rerun_resumes(samples, clean, tmp_path, monkeypatch):
    import zarr.storage

    out = tmp_path / "video.zarr"
    real_set = zarr.storage.LocalStore.set

    async def full(self, key, value):
        if key.endswith("c.1.0.0.0"):  # block 1's shard: the disk is full
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return await real_set(self, key, value)

    monkeypatch.setattr(zarr.storage.LocalStore, "set", full)
    with pytest.raises(StoreWriteFailed) as err:
        embed.embed_video_store(samples, out, **SWIN)
    msg = str(err.value)
    assert str(out) in msg and "rows 3..5" in msg and "No space left on device" in msg and "ENOSPC" in msg, msg
    assert "free disk space" in msg and "re-run embed-video" in msg and "resumes" in msg, msg
    assert err.value.errno == errno.ENOSPC
    work = partial_path(out)
    assert not out.exists() and sorted(read_block_records(records_path(work))) == [0]
    monkeypatch.setattr(zarr.storage.LocalStore, "set", real_set)
    embed.embed_video_store(samples, out, **SWIN)
    assert _files(out) == _files(clean)


@pytest.mark.slow
def test_the_cli_under_torchrun_equals_one_process(tmp_path, capsys):
    """stages/embed_video.py (what dvc.yaml runs) under torchrun, the pixels encoder, 130 rows =
    2 blocks of the default 128-row shards, against the CLI in-process."""
    from affordtissue.cli import main

    samples = write_decoded(tmp_path / "samples.h5", n=130)
    params = apply_overrides(repo_params(), {
        "device": "auto", "clip.frames": 4, "clip.stride": 2, "clip.px": [32, 32], "targets.px": [16, 16], "vision_encoder.amp": "none",
        "embed.launcher": "torchrun --standalone --nproc-per-node 2"})
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    args = ["--params", tmp_path / "params.yaml", "--samples", samples, "--encoder", "pixels", "--context", "clip"]
    res = _run(torchrun(2, ROOT / "stages" / "embed_video.py", *args, "--out", tmp_path / "dist.zarr"))
    assert res.returncode == 0, res.stderr[-4000:]
    assert main(["embed-video", *map(str, args), "--out", str(tmp_path / "one.zarr")]) == 0
    assert _files(tmp_path / "dist.zarr") == _files(tmp_path / "one.zarr")


# ---- the pieces: environment, device, threads, the launcher param ----

def test_ranks_come_from_the_torchrun_environment():
    assert distributed.Ranks.from_env({}) == distributed.Ranks()
    env = {"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2", "MASTER_ADDR": "h",
           "MASTER_PORT": "1"}
    r = distributed.Ranks.from_env(env)
    assert (r.rank, r.world, r.local_rank, r.local_world, r.distributed, r.leader) == (3, 4, 1, 2, True, False)
    with pytest.raises(ValueError, match=r"WORLD_SIZE=2 is set but \['RANK', 'LOCAL_RANK', 'MASTER_ADDR', "
                                         r"'MASTER_PORT'\] are not: start embed-video under torchrun"):
        distributed.Ranks.from_env({"WORLD_SIZE": "2"})
    with pytest.raises(ValueError, match="rank 5 of 4"):
        distributed.Ranks.from_env({**env, "RANK": "5"})


def test_each_rank_gets_its_device_and_threads():
    one, two = distributed.Ranks(), distributed.Ranks(1, 2, 1, 2)
    assert distributed.rank_device("cpu", two) == torch.device("cpu")
    assert distributed.rank_device("cuda", one) == torch.device("cuda")
    with pytest.raises(ValueError, match="device cuda:0 names one GPU, but torchrun started 2 ranks on this node"):
        distributed.rank_device("cuda:0", two)
    if torch.cuda.device_count() < 2:
        with pytest.raises(ValueError, match="local rank 1 has no GPU"):
            distributed.rank_device("cuda", two)
    cores = len(os.sched_getaffinity(0))
    assert distributed.rank_threads(one, {}) is None
    assert distributed.rank_threads(two, {}) == max(1, cores // 2)
    assert distributed.rank_threads(distributed.Ranks(0, 64, 0, 64), {}) == 1
    assert distributed.rank_threads(two, {"AFFORDTISSUE_THREADS": "3"}) == 3
    with pytest.raises(ValueError, match="AFFORDTISSUE_THREADS = '0'"):
        distributed.rank_threads(one, {"AFFORDTISSUE_THREADS": "0"})


@pytest.mark.parametrize("launcher, ok", [
    ("python", True), ("torchrun --standalone --nproc-per-node 4", True),
    ("torchrun --nnodes 2 --nproc-per-node 8 --node-rank $NODE_RANK --rdzv-backend c10d --rdzv-endpoint h:29500", True),
    ("mpirun -n 4 python", False), ("python3", False), ("", False), ("torchrunner", False),
])
def test_the_launcher_param_is_python_or_torchrun(launcher, ok):
    params = apply_overrides(repo_params(), {"embed.launcher": launcher}, validate_result=False)
    if ok:
        assert section(validate(params), "embed").launcher == launcher
    else:
        with pytest.raises(ConfigError, match=r"embed.launcher = .*expected python, or a torchrun command"):
            validate(params)


def test_dvc_yaml_starts_embed_video_with_the_launcher():
    stage = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]["embed_video"]["do"]
    assert stage["cmd"].startswith("${embed.launcher} stages/embed_video.py ")
    assert section(repo_params(), "embed").launcher == "python"


def test_an_unreadable_block_record_rebuilds_its_block(samples, clean, tmp_path, monkeypatch, caplog):
    from affordtissue.data.stores import block_record_path

    out = tmp_path / "video.zarr"
    real, calls = VideoEncoder.embed, []

    def dying(self, clips, context="clip"):
        calls.append(len(clips))
        if len(calls) == 6:  # the shape probe, blocks 0 and 1 (2 + 1 rows each, stored), then block 2 dies
            raise KeyboardInterrupt("killed")
        return real(self, clips, context)

    monkeypatch.setattr(VideoEncoder, "embed", dying)
    with pytest.raises(KeyboardInterrupt):
        embed.embed_video_store(samples, out, **SWIN)
    records = records_path(partial_path(out))
    assert sorted(read_block_records(records)) == [0, 1]
    block_record_path(records, 0).write_text('{"block": 0, "files": ')  # damaged on disk
    calls.clear()
    monkeypatch.setattr(VideoEncoder, "embed", lambda self, c, context="clip": (calls.append(len(c)), real(self, c, context))[1])
    with caplog.at_level(logging.WARNING):
        embed.embed_video_store(samples, out, **SWIN)
    assert "block-000000.json is unreadable or malformed" in caplog.text
    assert calls == [1, 2, 1, 2]  # the probe, block 0 again, block 2
    assert _files(out) == _files(clean)
