"""CSV tables of records (the per-frame metrics files), written atomically."""

from __future__ import annotations

import csv
import io

from affordtissue.io.atomic import write_text


def write_csv(path, rows: list[dict], columns=None) -> None:
    """Rows of dicts as CSV (floats rounded to 6 decimals), written atomically."""
    columns = list(columns or rows[0])
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (round(v, 6) if isinstance(v, float) else v) for k, v in r.items()})
    write_text(path, buf.getvalue())
