"""DVC stage `report`: a thin entry point; the work is in the library (`affordtissue report --help`)."""

import sys

from affordtissue.cli import main

if __name__ == "__main__":
    sys.exit(main(["report", *sys.argv[1:]]))
