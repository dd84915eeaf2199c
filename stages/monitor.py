"""DVC stage `monitor`: `affordtissue monitor` (its code: src/affordtissue/pipeline/monitor.py)."""

import sys

from affordtissue.cli import run_command
from affordtissue.pipeline import monitor

if __name__ == "__main__":
    sys.exit(run_command("monitor", monitor, sys.argv[1:]))
