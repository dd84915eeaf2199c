"""DVC stage `ablate`: a thin entry point; the work is in the library (`affordtissue ablate --help`)."""

import sys

from affordtissue.cli import main

if __name__ == "__main__":
    sys.exit(main(["ablate", *sys.argv[1:]]))
