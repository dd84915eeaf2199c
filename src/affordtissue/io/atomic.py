"""Atomic outputs, one scheme for files and folders: build at a temporary path beside the output,
then rename into place, so a failed run never leaves a half-written output and never destroys
the previous one.

The temporary path is `.<name>.tmp-<random><suffix>` in the output's folder (the suffix kept, so
writers that go by the extension, such as cv2.imwrite and numpy.savez, still work). A run killed
before its rename leaves such a path behind: the next write of the same output removes it. Files
and folders get the usual permissions (the umask's), not mkstemp's 0600.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import secrets
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

log = logging.getLogger(__name__)


# Errors of the disk, not of the program: a full disk or quota, a read-only filesystem.
DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG)


class OutputWriteFailed(OSError):
    """Writing an output failed on the disk (full, over quota, read-only): the output named is
    left as it was (the previous one, or none)."""

    def __str__(self) -> str:
        return str(self.strerror)


def _tmp_prefix(path: Path) -> str:
    return f".{path.name}.tmp-"


def stale_temps(path) -> list[Path]:
    """Temporary paths that earlier, interrupted writes of `path` left behind."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    return sorted(p for p in path.parent.iterdir() if p.name.startswith(_tmp_prefix(path)))


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    elif p.exists() or p.is_symlink():
        p.unlink()


def remove_stale(path) -> None:
    """Remove what interrupted writes of `path` left behind (logged)."""
    for p in stale_temps(path):
        log.info("removing %s, left by an interrupted write of %s", p, path)
        _remove(p)


@contextmanager
def replacing(path, folder: bool = False) -> Iterator[Path]:
    """Yield a temporary path to write `path`'s new content at (a fresh empty folder with
    `folder`, else a path where nothing exists yet); on success it replaces `path`, on an
    exception it is removed and `path` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(path)
    tmp = path.with_name(f"{_tmp_prefix(path)}{secrets.token_hex(4)}{path.suffix}")
    if folder:
        tmp.mkdir()
    try:
        yield tmp
        if folder:
            _replace_folder(tmp, path)
        else:
            os.replace(tmp, path)
    except OSError as err:
        _remove(tmp)
        if err.errno in DISK_ERRNOS and not isinstance(err, OutputWriteFailed):
            raise OutputWriteFailed(err.errno, f"{path}: writing it failed ({os.strerror(err.errno)}); the previous "
                                    f"{path.name} is kept as it was: free space and re-run") from err
        raise
    except BaseException:
        _remove(tmp)
        raise


def _replace_folder(tmp: Path, path: Path) -> None:
    """Swap a finished folder into place: the old one is moved aside first and removed last."""
    if not path.exists() and not path.is_symlink():
        os.replace(tmp, path)
        return
    if not path.is_dir():
        path.unlink()
        os.replace(tmp, path)
        return
    old = path.with_name(f"{_tmp_prefix(path)}{secrets.token_hex(4)}.old")
    os.rename(path, old)
    try:
        os.rename(tmp, path)
    except BaseException:
        os.rename(old, path)
        raise
    shutil.rmtree(old, ignore_errors=True)


def write_bytes(path, data: bytes) -> None:
    """Write `data` to `path` atomically, creating the folder."""
    with replacing(path) as tmp:
        tmp.write_bytes(data)


def write_text(path, text: str) -> None:
    """Write `text` (UTF-8) to `path` atomically, creating the folder."""
    write_bytes(path, text.encode("utf-8"))


def write_json(path, obj) -> None:
    """Write `obj` as indented JSON atomically."""
    write_text(path, json.dumps(obj, indent=2) + "\n")


def save_npz(path, arrays: dict) -> None:
    """An uncompressed .npz of `arrays` (name -> array), members in name order with fixed zip
    timestamps, so the same arrays give the same bytes (np.savez stamps the current time)."""
    import io
    import zipfile

    import numpy as np

    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            zf.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), buf.getvalue())
