"""The figures of ``make bench``: one JSON file shared by every benchmark, and aligned tables.

Each benchmark keeps its latest figures under a section of its own
(``"filter"``, ``"pipeline"``, ...) of ``bench/results.json``, so running one
leaves the others' in place::

    from qbfd.bench.results import record, table

    record("filter", {"sizes": {...}})   # merged into bench/results.json
    print(table([["size", "updates/s"], [1000, 5.1e6]]))

:func:`record` replaces its section whole, holding an exclusive lock on the
results' folder (two benchmarks finishing at once both land), and writes a
temporary file then renames it over the old one, so a reader never sees half
a file.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Sequence

#: ``bench/results.json`` of the checkout (``make bench`` installs it editable)
RESULTS = Path(__file__).with_name("results.json")


def record(section: str, data: dict[str, Any], path: str | Path = RESULTS) -> Path:
    """Store ``data`` as ``section`` of the results file, keeping every other section; returns the file.

    A missing or unreadable file starts empty, so a broken file never stops a benchmark from recording.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    folder = os.open(path.parent, os.O_RDONLY)
    try:
        fcntl.flock(folder, fcntl.LOCK_EX)
        try:
            results = json.loads(path.read_text())
        except (OSError, ValueError):
            results = {}
        if not isinstance(results, dict):
            results = {}
        results[section] = data
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as out:
                json.dump(results, out, indent=2, sort_keys=True)
                out.write("\n")
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise
    finally:
        os.close(folder)  # and the lock with it
    return path


def _cell(value: Any) -> str:
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        if abs(value) >= 1000:
            return f"{value:,.0f}"
        return f"{value:.3g}"
    if isinstance(value, int):
        return f"{value:,}"
    return str(value)


def table(rows: Sequence[Sequence[Any]]) -> str:
    """The rows as aligned text, the first row a header: numbers right-aligned, thousands separated."""
    cells = [[_cell(v) for v in row] for row in rows]
    widths = [max(len(row[i]) for row in cells if i < len(row)) for i in range(max(map(len, cells), default=0))]
    numeric = [all(isinstance(row[i], (int, float)) for row in rows[1:] if i < len(row)) for i in range(len(widths))]
    lines = []
    for k, row in enumerate(cells):
        padded = [c.rjust(w) if numeric[i] else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths))]
        lines.append("  ".join(padded).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)
