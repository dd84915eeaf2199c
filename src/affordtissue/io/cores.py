"""How many CPU threads a process of this package should use: the cores it may run on (its
affinity mask, capped by a cgroup CPU quota, as containers and batch schedulers set), split
between the processes that share them; $AFFORDTISSUE_THREADS overrides. How OpenMP's idle
threads wait (they sleep) is set on the package's import, before torch loads OpenMP
(`affordtissue.passive_openmp`)."""

from __future__ import annotations

import math
import os
from pathlib import Path

THREADS_ENV = "AFFORDTISSUE_THREADS"


def _cgroup_quota(root: Path) -> float | None:
    """CPUs of the cgroup quota (v2 cpu.max, or v1 cpu.cfs_quota_us / cpu.cfs_period_us), None
    when there is none."""
    try:
        quota, period = (root / "cpu.max").read_text().split()[:2]
        return None if quota == "max" else int(quota) / int(period)
    except (OSError, ValueError):
        pass
    try:
        quota = int((root / "cpu" / "cpu.cfs_quota_us").read_text())
        period = int((root / "cpu" / "cpu.cfs_period_us").read_text())
        return quota / period if quota > 0 and period > 0 else None
    except (OSError, ValueError):
        return None


def usable_cores(cgroup_root: str | Path = "/sys/fs/cgroup") -> int:
    """The cores this process may use: its affinity mask, capped by a cgroup quota (rounded up)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    quota = _cgroup_quota(Path(cgroup_root))
    return max(1, min(cores, math.ceil(quota)) if quota else cores)


def env_threads(env=None) -> int | None:
    """$AFFORDTISSUE_THREADS as a whole number >= 1, or None when unset."""
    env = os.environ if env is None else env
    if not env.get(THREADS_ENV):
        return None
    try:
        threads = int(env[THREADS_ENV])
    except ValueError:
        threads = 0
    if threads < 1:
        raise ValueError(f"${THREADS_ENV} = {env[THREADS_ENV]!r}: expected a whole number >= 1")
    return threads


def threads_per_process(processes: int, cores: int | None = None, env=None) -> int:
    """Torch CPU threads for each of `processes` processes sharing the usable cores (at least 1);
    $AFFORDTISSUE_THREADS when set."""
    return env_threads(env) or max(1, (cores or usable_cores()) // processes)


def process_threads(env=None) -> int | None:
    """Torch threads for a command running alone: $AFFORDTISSUE_THREADS when set; None (torch
    keeps the count it read) when $OMP_NUM_THREADS is set; else the usable cores. torch's own
    default counts the machine's cores, not the affinity mask or the cgroup quota."""
    env = os.environ if env is None else env
    if env_threads(env) is None and env.get("OMP_NUM_THREADS"):
        return None
    return threads_per_process(1, env=env)
