"""AffordTissue: where on the tissue will a tool act, before the action starts."""

import hashlib
from pathlib import Path

__version__ = "0.1.0"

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
