"""Writing result rows: CSV files and Markdown tables (one implementation for every command)."""

from __future__ import annotations

import csv
import dataclasses
import math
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


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``successes / trials``: ``(low, high)`` in [0, 1].

    Unlike the normal approximation it stays inside [0, 1] and is not empty at 0 or ``trials``.
    """
    from statistics import NormalDist

    if trials < 1 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials and trials >= 1, got {successes} of {trials}")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / trials
    denominator = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z / denominator * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials))
    low = 0.0 if successes == 0 else max(0.0, centre - half)  # exactly 0 and 1 at the ends, not round-off
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


def config_record(config) -> dict:
    """A run configuration (a dataclass, possibly nested) as JSON-able values: paths as text."""

    def plain(value):
        if isinstance(value, Path):
            return str(value)
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        return value

    return plain(dataclasses.asdict(config))
