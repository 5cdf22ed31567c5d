"""Run directories: ``config.json``, ``progress.csv``, ``summary.json`` and plots.

Every command that runs episodes writes the same files, so results can be compared
and scripted. ``progress.csv`` is appended and flushed one row at a time, so a run that
is stopped keeps every finished row. With ``tensorboard=True`` every numeric field of
each row is also logged as a TensorBoard scalar under ``DIR/tensorboard`` (needs the
optional ``tensorboard`` package: ``pip install 'mbplan[tensorboard]'``).
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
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


def changed_settings(
    saved: dict[str, Any],
    mine: dict[str, Any],
    free: tuple[str, ...] = (),
    legacy: dict[str, Any] | None = None,
) -> list[str]:
    """The settings a resume would change: keys whose values differ, ``free`` ones aside.

    Args:
        saved: the checkpoint's config.
        mine: the config of the run that would resume it.
        free: keys allowed to change on resume.
        legacy: for settings added after a checkpoint was written, the value its code
            had then (a key missing from ``saved`` is compared as this value).
    """
    old = {**(legacy or {}), **saved}
    keys = (set(old) | set(mine)) - set(free)
    return sorted(k for k in keys if k not in old or k not in mine or old[k] != mine[k])


class RunDir:
    """A folder holding one run's settings, progress and results.

    Args:
        path: the folder; created if missing.
        tensorboard: also log progress rows as TensorBoard scalars.

    Raises:
        ImportError: when TensorBoard logging is asked for but not installed.
    """

    def __init__(self, path: str | Path, *, tensorboard: bool = False) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self._progress_fields: list[str] | None = None
        self._rows = 0
        self._writer: Any = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as err:  # torch's module needs the tensorboard package
                raise ImportError(
                    "TensorBoard logging needs the tensorboard package: pip install 'mbplan[tensorboard]'"
                ) from err
            self._writer = SummaryWriter(log_dir=str(self.path / "tensorboard"))

    @property
    def checkpoint_dir(self) -> Path:
        """``DIR/checkpoint``, the last complete checkpoint."""
        return self.path / "checkpoint"

    def fresh_checkpoint_dir(self) -> Path:
        """An empty ``DIR/checkpoint.tmp`` to write the next checkpoint into."""
        tmp = self.path / "checkpoint.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        return tmp

    def commit_checkpoint(self, tmp: Path) -> Path:
        """Make the fully written ``tmp`` the checkpoint, so that one always exists.

        The old checkpoint is renamed aside before ``tmp`` takes its name, and removed
        only after; a kill between the two renames leaves ``checkpoint.old``, which
        :meth:`last_checkpoint` falls back to.
        """
        old = self.path / "checkpoint.old"
        if self.checkpoint_dir.exists():
            os.replace(self.checkpoint_dir, old)
        os.replace(tmp, self.checkpoint_dir)
        if old.exists():
            shutil.rmtree(old)
        return self.checkpoint_dir

    def last_checkpoint(self, marker: str = "state.pt") -> Path | None:
        """The folder of the last complete checkpoint (holding ``marker``), or None."""
        for path in (self.checkpoint_dir, self.path / "checkpoint.old"):  # .old: killed between renames
            if (path / marker).exists():
                return path
        return None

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

    def resume_progress(self, rows: int) -> None:
        """Continue ``progress.csv`` after its first ``rows`` rows, those the checkpoint
        being resumed holds: rows written after it (by a run killed before its next
        checkpoint) are dropped, and the next :meth:`append_progress` appends to the
        file instead of starting a new one."""
        out = self.path / "progress.csv"
        if not out.exists():
            return
        with out.open(newline="") as f:
            lines = list(csv.reader(f))
        if not lines:
            return
        header, body = lines[0], lines[1 : rows + 1]
        with out.open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(header)
            writer.writerows(body)
        self._progress_fields, self._rows = header, len(body)

    def append_progress(self, row: dict[str, Any], step: int | None = None) -> None:
        """Append one row (one episode or evaluation) to ``progress.csv``.

        Args:
            row: the row; its keys must be the same on every call.
            step: the TensorBoard step (the row's number by default).
        """
        if self._writer is not None:
            n = step if step is not None else self._rows
            for key, value in row.items():
                if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
                    self._writer.add_scalar(key, value, n)
            self._writer.flush()
        self._rows += 1
        out = self.path / "progress.csv"
        if self._progress_fields is None:
            self._progress_fields = list(row)
            with out.open("w", newline="") as f:
                csv.DictWriter(f, fieldnames=self._progress_fields).writeheader()
        with out.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=self._progress_fields).writerow(_jsonable(row))
