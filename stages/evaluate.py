"""DVC stage `evaluate`: `affordtissue evaluate` (its code: src/affordtissue/pipeline/evaluate.py)."""

import sys

from affordtissue.cli import run_command
from affordtissue.pipeline import evaluate

if __name__ == "__main__":
    sys.exit(run_command("evaluate", evaluate, sys.argv[1:]))
