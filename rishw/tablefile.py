"""Code tables on disk: the JSON that `rishw table --json` prints, or a CSV of states."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rishw.errors import ConfigError


def table_json(table: np.ndarray, bits: int, **extra) -> dict:
    """The JSON shape shared by `rishw table`, `rishw ris read` and plan files."""
    rows, cols = table.shape
    return {"rows": rows, "cols": cols, "bits": bits, **extra, "table": table.astype(int).tolist()}


def load_table(path: str | Path) -> np.ndarray:
    """Read a table from JSON ({"table": [[...]], ...} or a bare list of rows) or CSV.

    Shape and state range are checked by Surface.check_table, which knows the surface.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"table file {path}: cannot be read ({exc.strerror}); give the JSON of "
                          f"`rishw table --json` or a CSV of states") from None
    try:
        if text.lstrip().startswith(("{", "[")):
            data = json.loads(text)
            rows = data["table"] if isinstance(data, dict) else data
        else:
            rows = [[int(v) for v in line.replace(";", ",").split(",") if v.strip()]
                    for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
        table = np.array(rows)
        if table.ndim != 2 or not np.issubdtype(table.dtype, np.integer):
            raise ValueError("not a rectangular table of whole numbers")
    except (ValueError, KeyError, TypeError) as exc:
        what = "no \"table\" key" if isinstance(exc, KeyError) else str(exc)
        raise ConfigError(f"table file {path}: is not a code table ({what}); give the JSON of "
                          f"`rishw table --json` or a CSV with one row of states per line") from None
    return table
