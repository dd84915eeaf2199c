"""docs/report-screenshot.png from the committed run's page: reports/index.html opened in headless
Chromium (Debian's `chromium`) at 1280 px, the top of the page down to `--height` px.

    python benchmarks/report_screenshot.py [--page reports/index.html] [--out docs/report-screenshot.png]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

import chromium  # noqa: E402  (tests/chromium.py: the DevTools client the page test uses)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--page", type=Path, default=REPO / "reports" / "index.html")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "report-screenshot.png")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=1600)
    args = ap.parse_args()
    if chromium.chromium() is None:
        print("no chromium on PATH (Debian: apt-get install chromium)", file=sys.stderr)
        return 2
    with chromium.Browser() as b:
        got = b.load(args.page.resolve().as_uri(), width=args.width, height=args.height)
    if got.errors:
        print(f"{args.page}: the page logged errors: {got.errors}", file=sys.stderr)
        return 1
    tmp = args.out.with_name(f".{args.out.name}.tmp")
    tmp.write_bytes(got.screenshot)
    tmp.replace(args.out)
    print(f"wrote {args.out} ({len(got.screenshot)} bytes, {args.width}x{args.height} of {args.page})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
