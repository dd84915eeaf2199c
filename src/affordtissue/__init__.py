"""AffordTissue: where on the tissue will a tool act, before the action starts."""

import hashlib
import os
from pathlib import Path

__version__ = "0.1.0"
# What OpenMP (libgomp, torch's) reads for how a thread waits at a barrier; a user's setting wins.
OPENMP_WAIT_ENV = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")


def passive_openmp(env=None) -> bool:
    """Set OMP_WAIT_POLICY=PASSIVE in `env` (os.environ) unless a variable of OPENMP_WAIT_ENV is
    set; whether it set it. A thread spinning at a barrier for one that shares its core with
    another process holds its own core; a sleeping one gives it back (docs/benchmarks.md,
    "Threads beside a busy core"). OpenMP reads it when torch loads it: hence here, on import."""
    env = os.environ if env is None else env
    if any(env.get(k) for k in OPENMP_WAIT_ENV):
        return False
    env["OMP_WAIT_POLICY"] = "PASSIVE"
    return True


passive_openmp()

PACKAGE_ROOT = Path(__file__).resolve().parent


def package_sources() -> list[Path]:
    """Every .py file of the package, sorted: what a result cache keyed by code must hash."""
    return sorted(p for p in PACKAGE_ROOT.rglob("*.py") if "__pycache__" not in p.parts)


def sources_digest(paths) -> str:
    """sha256 (hex) over the package-relative names and bytes of `paths` (.py files of the
    package, or folders of it: every .py under each), in sorted order."""
    files = set()
    for p in map(Path, paths):
        files.update(q for q in p.rglob("*.py") if "__pycache__" not in q.parts) if p.is_dir() else files.add(p)
    h = hashlib.sha256()
    for f in sorted(files):
        h.update(f.resolve().relative_to(PACKAGE_ROOT).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def code_version(paths) -> str:
    """`<package version>+<sources_digest(paths)[:12]>`: what a store records of the code that
    made it."""
    return f"{__version__}+{sources_digest(paths)[:12]}"
