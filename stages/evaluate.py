"""DVC stage `evaluate`: a thin entry point; the work is in the library (`affordtissue evaluate --help`)."""

import sys

from affordtissue.cli import main

if __name__ == "__main__":
    sys.exit(main(["evaluate", *sys.argv[1:]]))
