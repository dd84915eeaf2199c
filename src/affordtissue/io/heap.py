"""Hand freed heap memory back to the operating system between large blocks (glibc malloc_trim).

A long embedding or streamed-training run allocates and frees the same large buffers (a block of
clips, encoder activations, a shard of features) many times. glibc keeps freed chunks in its
arenas, so the resident size creeps up with the number of blocks while the live heap stays flat:
`release_freed()` once per block keeps it near the live heap (docs/scale.md has the
measurements). A no-op where the C library has no malloc_trim (macOS, musl).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.cache
def _malloc_trim():
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None


def release_freed() -> None:
    """Return the heap's free memory to the OS (malloc_trim(0)); a few milliseconds."""
    trim = _malloc_trim()
    if trim is not None:
        trim(0)
