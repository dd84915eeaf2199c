"""DVC stage `import`: `affordtissue import` (its code: src/affordtissue/pipeline/ingest.py)."""

import sys

from affordtissue.cli import run_command
from affordtissue.pipeline import ingest

if __name__ == "__main__":
    sys.exit(run_command("import", ingest, sys.argv[1:]))
