"""An exclusive lock on an output that one run at a time may build (`OutputLock`).

The lock is an `fcntl.flock` on `<output>.lock`, a file beside the output (never inside it, so it
is no part of what DVC hashes). The holder writes its pid, host and start time into the file; a
second run finds the file locked and stops at once with a `LockHeld` naming the output and that
holder. The kernel drops a flock when its holder exits, however it exits: the file a killed run
leaves behind is taken over by the next run and blocks nothing. The holder removes the file when
it lets go.

On a filesystem that does not lock, the build goes on without a lock (logged).
"""

from __future__ import annotations

import datetime
import errno
import fcntl
import json
import logging
import os
import socket
from pathlib import Path

log = logging.getLogger(__name__)

# flock's answers when the filesystem does not lock (not: another process holds the lock).
UNSUPPORTED = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL)


class LockHeld(RuntimeError):
    """Another run holds the lock of the output this run was to build."""


def lock_path(path) -> Path:
    """The lock file of output `path`: `<path>.lock`, beside it."""
    path = Path(path)
    return path.with_name(path.name + ".lock")


def _holder(fd: int) -> dict:
    """What the holder wrote into the lock file ({} when it has not written yet)."""
    try:
        return json.loads(os.pread(fd, 4096, 0).decode("utf-8") or "{}")
    except (OSError, ValueError):
        return {}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # a process of another user
        return True
    return True


def describe_holder(info: dict) -> str:
    """'pid 123 on host h, since <time>' for a lock file's content."""
    if not isinstance(info, dict) or not isinstance(info.get("pid"), int):
        return "another process (it has not written its pid yet)"
    here = info.get("host") == socket.gethostname()
    gone = " (not running now: a process it started still holds the lock)" if here and not _alive(info["pid"]) else ""
    return f"pid {info['pid']}{gone} on host {info.get('host', '?')}, since {info.get('started', '?')}"


class OutputLock:
    """The exclusive lock of one output: `acquire()` or LockHeld, then `release()` (also on
    failure: release is a no-op when the lock is not held); also a context manager."""

    def __init__(self, path, what: str = "output"):
        self.path = Path(path)
        self.file = lock_path(self.path)
        self.what = what
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> None:
        if self._fd is not None:
            raise RuntimeError(f"{self.file}: this lock is already held by this process")
        self.file.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.file, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                who = describe_holder(_holder(fd))
                os.close(fd)
                raise LockHeld(f"{self.what} {self.path} is being built by another run, {who} (lock file "
                               f"{self.file}): wait for that run to end, or stop it; a lock is released when "
                               f"its process exits") from None
            except OSError as err:
                os.close(fd)
                if err.errno not in UNSUPPORTED:
                    raise
                log.warning("%s: cannot lock on this filesystem (%s); building %s without a lock", self.file,
                            os.strerror(err.errno), self.path)
                return
            # The holder before us removes the file as it lets go: a lock on a removed file is no
            # lock (a third run would create and lock a new one), so lock the file at the path.
            try:
                st = os.stat(self.file)
            except FileNotFoundError:
                st = None
            own = os.fstat(fd)
            if st is not None and (st.st_dev, st.st_ino) == (own.st_dev, own.st_ino):
                break
            os.close(fd)
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode("utf-8"), 0)
        self._fd = fd

    def release(self) -> None:
        """Remove the lock file, then let go (a run that opened it meanwhile finds it removed)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            self.file.unlink(missing_ok=True)
        finally:
            os.close(fd)

    def __enter__(self) -> "OutputLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
