"""DVC stage `synthesize`: `affordtissue synthesize` (its code: src/affordtissue/pipeline/synthesize.py)."""

import sys

from affordtissue.cli import run_command
from affordtissue.pipeline import synthesize

if __name__ == "__main__":
    sys.exit(run_command("synthesize", synthesize, sys.argv[1:]))
