"""DVC stage `synthesize`: a thin entry point; the work is in the library (`affordtissue synthesize --help`)."""

import sys

from affordtissue.cli import main

if __name__ == "__main__":
    sys.exit(main(["synthesize", *sys.argv[1:]]))
