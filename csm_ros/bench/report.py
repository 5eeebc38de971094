"""Plain-text tables and JSON files of benchmark results."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Sequence

from .provenance import header_lines


def fmt(value: Any, digits: int = 3) -> str:
    """A table cell: floats with `digits` significant decimals, NaN as '-'."""
    if isinstance(value, bool) or value is None:
        return "-" if value is None else str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "-"
        if value != 0 and (abs(value) >= 1e6 or abs(value) < 10 ** -digits):
            return f"{value:.{digits}g}"
        return f"{value:.{digits}f}"
    return str(value)


def table(columns: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """Left-aligned text table with a header row and a rule."""
    cells = [[str(c) for c in columns]] + [[fmt(v) for v in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(columns))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def emit(header: dict, text: str, result: dict, json_path: str | None) -> None:
    """Print the provenance header and `text`; write ``{"header", "result"}`` to `json_path`."""
    print("\n".join(header_lines(header)))
    print(text, flush=True)
    if json_path:
        path = Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"header": header, "result": result}, indent=2, default=_jsonable) + "\n")
        print(f"# wrote {path}")


def _jsonable(obj):
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, (set, tuple)):
        return list(obj)
    return str(obj)
