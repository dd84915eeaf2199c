"""DVC stage `embed_text`: a thin entry point; the work is in the library (`affordtissue embed-text --help`)."""

import sys

from affordtissue.cli import main

if __name__ == "__main__":
    sys.exit(main(["embed-text", *sys.argv[1:]]))
