"""DVC stage `ablate`: `affordtissue ablate` (its code: src/affordtissue/pipeline/ablate.py)."""

import sys

from affordtissue.cli import run_command
from affordtissue.pipeline import ablate

if __name__ == "__main__":
    sys.exit(run_command("ablate", ablate, sys.argv[1:]))
