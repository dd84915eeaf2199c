"""DVC stage `import`: a thin entry point; the work is in the library (`affordtissue import --help`)."""

import sys

from affordtissue.cli import main

if __name__ == "__main__":
    sys.exit(main(["import", *sys.argv[1:]]))
