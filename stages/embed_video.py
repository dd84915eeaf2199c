"""DVC stage `embed_video`: a thin entry point; the work is in the library (`affordtissue embed-video --help`)."""

import sys

from affordtissue.cli import main

if __name__ == "__main__":
    sys.exit(main(["embed-video", *sys.argv[1:]]))
