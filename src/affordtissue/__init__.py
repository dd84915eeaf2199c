"""AffordTissue: where on the tissue will a tool act, before the action starts."""

from pathlib import Path

__version__ = "0.1.0"

PACKAGE_ROOT = Path(__file__).resolve().parent


def package_sources() -> list[Path]:
    """Every .py file of the package, sorted: what a result cache keyed by code must hash."""
    return sorted(p for p in PACKAGE_ROOT.rglob("*.py") if "__pycache__" not in p.parts)
