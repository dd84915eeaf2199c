"""Where a process runs: its place in a torchrun job (`Ranks`), the process group, its device and
its CPU threads; and the devices of an ablation's seed workers (`seed_devices`).

A plain run is world 1 (`Ranks()`); under torchrun (WORLD_SIZE > 1) rank 0 is the leader that
prepares and finishes shared work (`Ranks.from_leader`) and every rank reports its failure to
all (`Ranks.gather`), so no rank waits forever on a dead peer's collective.
"""

from __future__ import annotations

import datetime
import os
from contextlib import contextmanager
from dataclasses import dataclass

from affordtissue.io.cores import env_threads, threads_per_process

GROUP_TIMEOUT_S = 1800


class RankFailed(RuntimeError):
    """Another rank of a distributed embed run failed: nothing was marked complete."""


@dataclass(frozen=True)
class Ranks:
    """This process's place in a torchrun job (`WORLD_SIZE` etc.); world 1 is a plain run."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1

    @classmethod
    def from_env(cls, env=None) -> "Ranks":
        env = os.environ if env is None else env
        try:
            world = int(env.get("WORLD_SIZE", "1"))
            if world <= 1:
                return cls()
            missing = [k for k in ("RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT") if k not in env]
            if missing:
                raise ValueError(f"WORLD_SIZE={world} is set but {missing} are not: start embed-video under "
                                 f"torchrun (docs/pipeline.md, Distributed embedding)")
            ranks = cls(int(env["RANK"]), world, int(env["LOCAL_RANK"]), int(env.get("LOCAL_WORLD_SIZE", world)))
        except (TypeError, ValueError) as err:
            raise ValueError(f"torchrun environment: {err}") from None
        if not (0 <= ranks.rank < world and 0 <= ranks.local_rank < ranks.local_world):
            raise ValueError(f"torchrun environment: rank {ranks.rank} of {world}, local rank {ranks.local_rank} "
                             f"of {ranks.local_world}")
        return ranks

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def leader(self) -> bool:
        return self.rank == 0

    def gather(self, obj) -> list:
        """`obj` of every rank, in rank order (a collective: every rank waits for all)."""
        if not self.distributed:
            return [obj]
        import torch.distributed as dist

        out = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def from_leader(self, fn, what: str):
        """fn() run by rank 0 alone, its result (or the news of its failure) sent to every rank."""
        if not self.distributed:
            return fn()
        import torch.distributed as dist

        box = [None]
        if self.leader:
            try:
                box = [("ok", fn())]
            except Exception as err:
                dist.broadcast_object_list([("error", f"{type(err).__name__}: {err}")], src=0)
                raise
        dist.broadcast_object_list(box, src=0)
        status, value = box[0]
        if status == "error":
            raise RankFailed(f"rank 0 failed while {what}: {value}")
        return value


@contextmanager
def process_group(ranks: Ranks, device):
    """The torch.distributed process group of a torchrun job (nccl on CUDA, gloo on the CPU);
    nothing for one process, or when the caller already made one."""
    import torch
    import torch.distributed as dist

    if not ranks.distributed or dist.is_initialized():
        yield
        return
    timeout = datetime.timedelta(seconds=GROUP_TIMEOUT_S)
    if device.type == "cuda":
        torch.cuda.set_device(device)
        dist.init_process_group("nccl", timeout=timeout, device_id=device)
    else:
        dist.init_process_group("gloo", timeout=timeout)
    yield  # left to the process's exit after a failure: a collective with a dead peer can hang
    dist.destroy_process_group()


def rank_device(device, ranks: Ranks):
    """The torch device of this rank: `cuda` (or `auto` resolved to it) is cuda:LOCAL_RANK when
    several ranks run; one named GPU (cuda:N) for several ranks on a node is an error."""
    import torch

    device = torch.device(device)
    if device.type != "cuda" or not ranks.distributed:
        return device
    if device.index is not None:
        if ranks.local_world > 1:
            raise ValueError(f"device {device} names one GPU, but torchrun started {ranks.local_world} ranks "
                             f"on this node: set device to auto or cuda (rank r uses cuda:LOCAL_RANK)")
        return device
    if ranks.local_rank >= torch.cuda.device_count():
        raise ValueError(f"local rank {ranks.local_rank} has no GPU: this node has {torch.cuda.device_count()}; "
                         f"start at most that many ranks per node (--nproc-per-node)")
    return torch.device("cuda", ranks.local_rank)


def rank_threads(ranks: Ranks, env=None) -> int | None:
    """CPU threads for this process: $AFFORDTISSUE_THREADS when set, else the cores this
    process may use divided by the ranks on its node (at least 1) when several run, else
    None (torch's default). The thread count does not change the stored bits (docs/pipeline.md)."""
    if not ranks.distributed:
        return env_threads(env)
    return threads_per_process(ranks.local_world, env=env)


def seed_devices(device, n_seeds: int, cuda_count: int) -> list[str]:
    """The device of each seed's worker: `auto`/`cuda` spread over the CUDA devices (seed i on
    cuda:(i % count)); an explicit cuda:K or cpu pins every worker."""
    import torch

    device = torch.device(device)
    if device.type == "cuda" and device.index is None and cuda_count > 1:
        return [f"cuda:{i % cuda_count}" for i in range(n_seeds)]
    return [str(device)] * n_seeds
