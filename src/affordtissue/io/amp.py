"""Autocast for the encoders and the decoder's training loop.

`resolve_amp(amp, device)` turns auto | bf16 | fp16 | none into the dtype used on that device;
`autocast(amp, device)` is the matching context manager.
"""

from __future__ import annotations

import contextlib
from functools import lru_cache
from pathlib import Path

from affordtissue.constants import AMP_CHOICES

_AMP_DTYPES = {"bf16": "bfloat16", "fp16": "float16"}


def _cpuinfo_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):  # x86 | aarch64
            return set(value.split())
    return set()


@lru_cache(maxsize=None)
def cpu_has_native_bf16() -> bool:
    """Does this CPU compute bf16 natively (x86 AMX or AVX512_BF16; aarch64 BF16)?

    torch.backends.cpu.get_cpu_capability() says only "AVX512" on AMX machines, so it cannot tell;
    torch's own probes (torch.cpu._is_amx_tile_supported / _is_avx512_bf16_supported, what oneDNN
    dispatches on) are asked first, then /proc/cpuinfo's flags. Without native bf16, autocast
    emulates it, slower than fp32 (docs/benchmarks.md).
    """
    import torch

    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        fn = getattr(torch.cpu, probe, None)
        if fn is not None:
            try:
                if fn():
                    return True
            except Exception:  # noqa: BLE001 - a private probe; fall back to cpuinfo
                pass
    return bool(_cpuinfo_flags() & {"amx_bf16", "avx512_bf16", "bf16"})


def resolve_amp(amp: str, device) -> str:
    """The autocast dtype to use, "bf16" | "fp16" | "none", for a requested auto | bf16 | fp16 | none.

    auto: bf16 where the device has it natively (CUDA: torch.cuda.is_bf16_supported(); CPU:
    cpu_has_native_bf16()), else fp16 on CUDA, else none. An explicit bf16 / fp16 is honoured as
    asked (a store made with it can be reproduced anywhere); on a device type without autocast
    support (e.g. mps for bf16 in old torch) torch.autocast itself will say so.
    """
    import torch

    amp = str(amp).lower()
    if amp not in AMP_CHOICES:
        raise ValueError(f"amp {amp!r}; choose one of {list(AMP_CHOICES)}")
    if amp != "auto":
        return amp
    dev = torch.device(device)
    if dev.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported(including_emulation=False) else "fp16"
    if dev.type == "cpu":
        return "bf16" if cpu_has_native_bf16() else "none"
    return "none"


def autocast(amp: str, device):
    """torch.autocast for a resolved or requested amp on `device` (a no-op context for none)."""
    import torch

    resolved = resolve_amp(amp, device)
    if resolved == "none":
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=getattr(torch, _AMP_DTYPES[resolved]))
