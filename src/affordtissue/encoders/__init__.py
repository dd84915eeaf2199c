"""Frozen encoders, run once by the embed stages: text (`text.py`), video (`video.py`) and
per-frame (`frame.py`); weight files and the offline switch in `weights.py`.

This file imports nothing of the folder, so a stage that needs only `weights.py` runs (and DVC
hashes) no model code.
"""

from __future__ import annotations

from pathlib import Path

import affordtissue


def code_version() -> str:
    """The version of the encoder code (every module of this folder) that an embedding store records."""
    return affordtissue.code_version([Path(__file__).parent])


