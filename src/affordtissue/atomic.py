"""Atomic writes: a temporary file in the same folder, then a rename, so a failed run never
leaves a half-written output and never destroys the previous one."""

from __future__ import annotations

import json
import os
from pathlib import Path


def write_text(path, text: str) -> None:
    """Write `text` to `path` atomically, creating the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_json(path, obj) -> None:
    """Write `obj` as indented JSON atomically."""
    write_text(path, json.dumps(obj, indent=2) + "\n")
