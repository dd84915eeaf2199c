"""DVC stage `veers`: a thin entry point; the work is in the library (`affordtissue veers --help`)."""

import sys

from affordtissue.cli import main

if __name__ == "__main__":
    sys.exit(main(["veers", *sys.argv[1:]]))
