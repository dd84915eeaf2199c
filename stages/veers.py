"""DVC stage `veers`: `affordtissue veers` (its code: src/affordtissue/pipeline/veers.py)."""

import sys

from affordtissue.cli import run_command
from affordtissue.pipeline import veers

if __name__ == "__main__":
    sys.exit(run_command("veers", veers, sys.argv[1:]))
