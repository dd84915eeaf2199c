"""DVC stage `train`: a thin entry point; the work is in the library (`affordtissue train --help`)."""

import sys

from affordtissue.cli import main

if __name__ == "__main__":
    sys.exit(main(["train", *sys.argv[1:]]))
