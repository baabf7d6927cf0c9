"""Writing result rows: CSV files and Markdown tables (one implementation for every command)."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path


def write_csv(path: str | Path, rows: list[dict], columns: Sequence[str]) -> None:
    """Write ``rows`` (dicts) to ``path`` with the header ``columns``, in that order."""
    with Path(path).open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(columns))
        writer.writeheader()
        for row in rows:
            writer.writerow({c: row[c] for c in columns})


def markdown_table(rows: list[dict], columns: Sequence[str]) -> str:
    """A Markdown table of ``rows`` with ``columns``; floats to 4 significant digits."""
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        cells = []
        for c in columns:
            value = row[c]
            cells.append(f"{value:.4g}" if isinstance(value, float) else str(value))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
