"""DVC stage `decode`: a thin entry point; the work is in the library (`affordtissue decode --help`)."""

import sys

from affordtissue.cli import main

if __name__ == "__main__":
    sys.exit(main(["decode", *sys.argv[1:]]))
