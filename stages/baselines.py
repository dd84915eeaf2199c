"""DVC stage `baselines`: `affordtissue baselines` (its code: src/affordtissue/pipeline/baselines.py)."""

import sys

from affordtissue.cli import run_command
from affordtissue.pipeline import baselines

if __name__ == "__main__":
    sys.exit(run_command("baselines", baselines, sys.argv[1:]))
