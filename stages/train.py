"""DVC stage `train`: `affordtissue train` (its code: src/affordtissue/pipeline/train.py)."""

import sys

from affordtissue.cli import run_command
from affordtissue.pipeline import train

if __name__ == "__main__":
    sys.exit(run_command("train", train, sys.argv[1:]))
