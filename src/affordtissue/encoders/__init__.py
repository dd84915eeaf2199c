"""Frozen encoders, run once by the embed stages: text (`text.py`) and video (`video.py`).

Heavy imports (transformers, torchvision) happen inside the loaders, so importing this package
is cheap.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import affordtissue

# Files whose edits change what a store holds: a store records their hash as its code version.
_SOURCES = ("encoders/__init__.py", "encoders/text.py", "encoders/video.py")


def code_version() -> str:
    """`<package version>+<sha256[:12] of the encoder sources>`."""
    root = Path(affordtissue.__file__).parent
    h = hashlib.sha256()
    for rel in _SOURCES:
        h.update(rel.encode() + b"\0" + (root / rel).read_bytes() + b"\0")
    return f"{affordtissue.__version__}+{h.hexdigest()[:12]}"


def file_sha256(paths) -> str:
    """sha256 over the bytes of one file or a sorted list of files (streamed)."""
    paths = [Path(paths)] if isinstance(paths, (str, Path)) else sorted(Path(p) for p in paths)
    h = hashlib.sha256()
    for p in paths:
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()
