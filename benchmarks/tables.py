"""What the benchmark scripts share: writing a result table as CSV (the rows) and Markdown (the text printed)."""

from __future__ import annotations

import csv
import os
from typing import Any


def write_results(out: str | None, name: str, rows: list[dict[str, Any]], text: str) -> None:
    """Print ``text``; with ``out``, write ``<out>/<name>.csv`` from ``rows`` and ``<out>/<name>.md`` holding ``text``."""
    print(text)
    if out is None:
        return
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, f"{name}.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    with open(os.path.join(out, f"{name}.md"), "w") as f:
        f.write(text + "\n")
