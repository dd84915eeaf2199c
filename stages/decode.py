"""DVC stage `decode`: `affordtissue decode` (its code: src/affordtissue/pipeline/decode.py)."""

import sys

from affordtissue.cli import run_command
from affordtissue.pipeline import decode

if __name__ == "__main__":
    sys.exit(run_command("decode", decode, sys.argv[1:]))
