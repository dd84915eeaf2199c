"""DVC stage `baselines`: a thin entry point; the work is in the library (`affordtissue baselines --help`)."""

import sys

from affordtissue.cli import main

if __name__ == "__main__":
    sys.exit(main(["baselines", *sys.argv[1:]]))
