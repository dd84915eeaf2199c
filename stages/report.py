"""DVC stage `report`: `affordtissue report` (its code: src/affordtissue/pipeline/report.py)."""

import sys

from affordtissue.cli import run_command
from affordtissue.pipeline import report

if __name__ == "__main__":
    sys.exit(run_command("report", report, sys.argv[1:]))
