"""Run directories: ``config.json``, ``progress.csv``, ``summary.json`` and plots.

Every command that runs episodes writes the same files, so results can be compared
and scripted. ``progress.csv`` is appended and flushed one row at a time, so a run that
is stopped keeps every finished row.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if hasattr(value, "item") and callable(value.item):
        return _jsonable(value.item())
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    return str(value)


class RunDir:
    """A folder holding one run's settings, progress and results.

    Args:
        path: the folder; created if missing.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self._progress_fields: list[str] | None = None

    def write_json(self, name: str, data: dict[str, Any]) -> Path:
        """Write ``data`` as pretty JSON to ``name`` in the folder."""
        out = self.path / name
        tmp = out.with_suffix(out.suffix + ".tmp")
        tmp.write_text(json.dumps(_jsonable(data), indent=2, sort_keys=True) + "\n")
        tmp.replace(out)
        return out

    def write_config(self, config: dict[str, Any]) -> Path:
        """``config.json``: every setting of the run."""
        return self.write_json("config.json", config)

    def write_summary(self, summary: dict[str, Any]) -> Path:
        """``summary.json``: the run's final figures."""
        return self.write_json("summary.json", summary)

    def append_progress(self, row: dict[str, Any]) -> None:
        """Append one row (one episode or evaluation) to ``progress.csv``."""
        out = self.path / "progress.csv"
        if self._progress_fields is None:
            self._progress_fields = list(row)
            with out.open("w", newline="") as f:
                csv.DictWriter(f, fieldnames=self._progress_fields).writeheader()
        with out.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=self._progress_fields).writerow(_jsonable(row))
