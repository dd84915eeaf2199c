"""DVC stage `embed_text`: `affordtissue embed-text` (its code: src/affordtissue/pipeline/embed.py)."""

import sys

from affordtissue.cli import run_command
from affordtissue.pipeline import embed

if __name__ == "__main__":
    sys.exit(run_command("embed-text", embed, sys.argv[1:]))
