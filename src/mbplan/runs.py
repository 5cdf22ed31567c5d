"""Run directories: ``config.json``, ``progress.csv``, ``summary.json`` and plots.

Every command that runs episodes writes the same files, so results can be compared
and scripted. ``progress.csv`` is appended and flushed one row at a time, so a run that
is stopped keeps every finished row. With ``tensorboard=True`` every numeric field of
each row is also logged as a TensorBoard scalar under ``DIR/tensorboard`` (needs the
optional ``tensorboard`` package: ``pip install 'mbplan[tensorboard]'``).

One rule for every command (:meth:`RunDir.claim`): a command writes only into a new or
empty folder, or, resuming, into a run of the same command; anything else is refused
in one line naming what is there. ``--out`` is checked (not a file, creatable,
writable) before any work. ``run.json`` records the command, the mbplan version and
the command line that made the run.

Checkpoints are data, not code: :func:`save_state` stores numpy arrays as tensors and
:func:`load_state` reads with ``torch.load(weights_only=True)``, so a ``state.pt``
whose pickle would call anything else is refused without running it. Each checkpoint
is written into ``checkpoint.tmp`` and swapped in; the one before is kept as
``checkpoint.old``, and :meth:`RunDir.load_checkpoint` falls back to it, saying so,
when the newest is damaged (a truncated file, a kill inside the swap).
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import pickle
import re
import shutil
import signal
import sys
import zipfile
from collections.abc import Callable, Iterator
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch

T = TypeVar("T")

#: The file that marks a folder as an mbplan run and names the command that made it.
RUN_FILE = "run.json"


class RunError(ValueError):
    """A run folder or checkpoint that cannot be used; the message names the path and why."""


class CheckpointError(RunError):
    """A checkpoint file that is damaged, missing, or would need code to load."""


def mbplan_version() -> str:
    """The installed mbplan's version (``"unknown"`` when run from a bare source tree)."""
    try:
        from importlib.metadata import version

        return version("mbplan")
    except Exception:  # noqa: BLE001 - any metadata failure means "not installed"
        return "unknown"


def check_out(path: str | Path, writable: bool = True) -> Path:
    """Check that ``path`` can be a run folder, before any work is done.

    It may exist as a folder, or not yet exist below a writable folder; a file in its
    place or on the way to it, or (``writable``) a folder it cannot write, is refused.
    A run that is only read (:func:`mbplan.agents.load_trained`) may lie in a folder
    this process cannot write.

    Raises:
        RunError: naming the path and the reason.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise RunError(f"--out {path}: is a file, not a folder")
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise RunError(f"--out {path}: {probe} is not a folder, so none can be made there")
    if writable and not os.access(probe, os.W_OK | os.X_OK):
        raise RunError(f"--out {path}: {probe} is not writable")
    return path


def _to_safe(value: Any) -> Any:
    """``value`` with numpy arrays as tagged tensors and numpy scalars as Python numbers."""
    if isinstance(value, np.ndarray):
        return {"__ndarray__": torch.from_numpy(np.ascontiguousarray(value).copy())}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _to_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_to_safe(v) for v in value]
    if isinstance(value, tuple):
        return tuple(_to_safe(v) for v in value)
    return value


def _from_safe(value: Any) -> Any:
    if isinstance(value, dict):
        if set(value) == {"__ndarray__"}:
            return value["__ndarray__"].numpy()
        return {k: _from_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_from_safe(v) for v in value]
    if isinstance(value, tuple):
        return tuple(_from_safe(v) for v in value)
    return value


def _numpy_data() -> list[Any]:
    """The numpy callables a pickle of plain arrays, dtypes and scalars needs (checkpoints
    written before :func:`save_state` hold numpy arrays): each builds data, none runs code
    a pickle chooses (``_reconstruct`` makes an empty array of an allowed class)."""
    core = getattr(np, "_core", None) or np.core
    dtypes = [type(np.dtype(t)) for t in ("f4", "f8", "i4", "i8", "u1", "u4", "u8", "b1")]
    return [core.multiarray._reconstruct, core.multiarray.scalar, np.ndarray, np.dtype, *dtypes]


_NUMPY_DATA = _numpy_data()


def save_state(state: dict[str, Any], file: str | Path) -> None:
    """Write a checkpoint's state (tensors, numbers, strings, numpy arrays, containers).

    Raises:
        CheckpointError: when ``state`` holds an object :func:`load_state` would refuse.
    """
    safe = _to_safe(state)
    torch.save(safe, file)
    try:  # a state this cannot read back is a bug of the writer, found here, not on resume
        with torch.serialization.safe_globals(_NUMPY_DATA):
            torch.load(file, weights_only=True)
    except pickle.UnpicklingError as err:
        raise CheckpointError(f"{file}: the state holds an object that is not plain data: {err}") from None


def load_state(file: str | Path) -> dict[str, Any]:
    """Read a checkpoint's state written by :func:`save_state`, as data only.

    Raises:
        CheckpointError: the file is missing, damaged, or its pickle would call code
            (refused before any of it runs).
    """
    file = Path(file)
    if not file.exists():
        raise CheckpointError(f"{file}: missing")
    try:
        with torch.serialization.safe_globals(_NUMPY_DATA):
            state = torch.load(file, weights_only=True)
    except pickle.UnpicklingError as err:
        text = str(err)
        code = re.search(r"Unsupported global: GLOBAL (\S+)", text)
        if code:  # torch's data-only unpickler stopped at a callable: nothing of it ran
            raise CheckpointError(f"{file}: refused, its pickle would run code ({code.group(1)})") from None
        detail = re.search(r"WeightsUnpickler error:\s*(.+?)(?:\n\n|$)", text, re.S)
        reason = " ".join((detail.group(1) if detail else text).split())[:120]
        raise CheckpointError(f"{file}: damaged (not a readable checkpoint: {reason})") from None
    except (EOFError, RuntimeError, OSError, zipfile.BadZipFile, ValueError) as err:
        raise CheckpointError(f"{file}: damaged ({type(err).__name__}: {str(err)[:120]})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{file}: holds {type(state).__name__}, not a checkpoint's state")
    return _from_safe(state)


def check_command(state: dict[str, Any], command: str, path: Path) -> None:
    """Refuse to resume a checkpoint written by another command (older ones name none)."""
    wrote = state.get("command")
    if wrote is not None and wrote != command:
        raise RunError(f"--resume: {path} was written by `mbplan {wrote}`, not `mbplan {command}`")


def read_file(file: str | Path, reader: Callable[[Path], T]) -> T:
    """``reader(file)``, with a missing or damaged file raised as :class:`CheckpointError`."""
    file = Path(file)
    if not file.exists():
        raise CheckpointError(f"{file}: missing")
    try:
        return reader(file)
    except (EOFError, OSError, zipfile.BadZipFile, KeyError, ValueError, SyntaxError) as err:
        if isinstance(err, RunError):
            raise
        raise CheckpointError(f"{file}: damaged ({type(err).__name__}: {str(err)[:120]})") from None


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


@contextlib.contextmanager
def stop_signals(handler: Callable[[int, Any], None]) -> Iterator[None]:
    """``handler`` for SIGINT and SIGTERM inside the block, the previous handlers after.

    Every training loop takes both itself: SIGTERM (a scheduler's, a sweep's) otherwise
    kills without a checkpoint, and a process started in the background inherits SIGINT
    ignored, so Python installs no KeyboardInterrupt of its own. The handler only notes
    the signal; the loop checkpoints at its next safe point.
    """
    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


class RunDir:
    """A folder holding one run's settings, progress and results.

    Args:
        path: the folder; created if missing.
        tensorboard: also log progress rows as TensorBoard scalars.

    Raises:
        ImportError: when TensorBoard logging is asked for but not installed.
    """

    def __init__(self, path: str | Path, *, tensorboard: bool = False) -> None:
        self.path = check_out(path, writable=False)  # writing is checked by claim(), before any work
        self._progress_fields: list[str] | None = None
        self._rows = 0
        self._writer: Any = None
        self._writer_class: Any = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as err:  # torch's module needs the tensorboard package
                raise ImportError(
                    "TensorBoard logging needs the tensorboard package: pip install 'mbplan[tensorboard]'"
                ) from err
            self._writer_class = SummaryWriter

    def _ensure(self) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        if self._writer_class is not None and self._writer is None:
            self._writer = self._writer_class(log_dir=str(self.path / "tensorboard"))

    def owner(self) -> str | None:
        """The command that made the run in this folder (None: no mbplan run here).

        A folder from before ``run.json`` that holds a checkpoint counts as a run of
        an unknown command (``"?"``).
        """
        marker = self.path / RUN_FILE
        if marker.exists():
            try:
                return str(json.loads(marker.read_text())["command"])
            except (ValueError, KeyError, TypeError):
                return "?"
        legacy = ("checkpoint", "checkpoint.old", "checkpoint.pt")
        return "?" if any((self.path / name).exists() for name in legacy) else None

    def claim(self, command: str, resume: bool = False, reuse: bool = False, dry_run: bool = False) -> None:
        """Take the folder for ``command`` under the run-folder rule, before any work.

        Args:
            command: e.g. ``"train pets"`` or ``"plan"``.
            resume: continue the run of the same command that is there (a new or
                empty folder starts one).
            reuse: the command may write again over its own earlier output (demos,
                which redraw the same pictures).
            dry_run: only check; nothing is created or written.

        Raises:
            RunError: the folder cannot be written, or holds something else or another
                command's run; the message names what is there.
        """
        check_out(self.path)  # writable, or refused in one line
        owner = self.owner() if self.path.is_dir() else None
        entries = sorted(p.name for p in self.path.iterdir()) if self.path.is_dir() else []
        if resume and owner is None and entries:
            raise RunError(f"--resume: {self.path} holds files but no mbplan run ({', '.join(entries[:4])})")
        if resume and owner is not None:
            if owner not in (command, "?"):
                raise RunError(
                    f"--resume: {self.path} holds a `mbplan {owner}` run, not `mbplan {command}`; "
                    "resume it with the command that wrote it"
                )
        elif entries and not (reuse and owner == command):
            shown = ", ".join(entries[:4]) + (", ..." if len(entries) > 4 else "")
            what = f"a `mbplan {owner}` run" if owner not in (None, "?") else ("a run" if owner else "files")
            hint = (
                "pass --resume to continue it, or another --out" if owner == command else "pass another --out"
            )
            raise RunError(f"--out {self.path} already holds {what} ({shown}); {hint}")
        if dry_run:
            return
        self._ensure()
        if not (self.path / RUN_FILE).exists() or not resume:
            self.write_json(
                RUN_FILE,
                dict(
                    command=command,
                    mbplan_version=mbplan_version(),
                    argv=list(sys.argv),
                    created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
                ),
            )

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

        The checkpoint before becomes ``checkpoint.old`` (the one before that is
        removed first), then ``tmp`` takes the name: a kill at any moment leaves
        ``checkpoint`` or ``checkpoint.old`` whole, and a damaged newest checkpoint has
        the previous one to fall back to (:meth:`load_checkpoint`).
        """
        old = self.path / "checkpoint.old"
        if self.checkpoint_dir.exists():
            if old.exists():
                shutil.rmtree(old)
            os.replace(self.checkpoint_dir, old)
        os.replace(tmp, self.checkpoint_dir)
        return self.checkpoint_dir

    def write_checkpoint(self, write: Callable[[Path], None]) -> Path:
        """Write a checkpoint with ``write(folder)`` into a fresh folder and swap it in.

        Raises:
            RunError: the write failed (e.g. a full disk); the previous checkpoint is
                left as it was and the message says so.
        """
        tmp = self.fresh_checkpoint_dir()
        try:
            write(tmp)
        except OSError as err:
            shutil.rmtree(tmp, ignore_errors=True)
            reason = os.strerror(err.errno) if err.errno else str(err)
            kept = "the previous checkpoint is kept" if self.checkpoint_dir.exists() else "no checkpoint yet"
            raise RunError(f"writing a checkpoint into {self.path} failed ({reason}); {kept}") from None
        return self.commit_checkpoint(tmp)

    def checkpoints(self) -> Iterator[Path]:
        """The checkpoint folders to try, newest first."""
        yield self.checkpoint_dir
        yield self.path / "checkpoint.old"

    def last_checkpoint(self, marker: str = "state.pt") -> Path | None:
        """The folder of the newest checkpoint holding ``marker``, or None."""
        for path in self.checkpoints():
            if (path / marker).exists():
                return path
        return None

    def start_over(self, quiet: bool = False) -> None:
        """A resumed run with no checkpoint yet starts from the beginning: rows written
        before its first checkpoint are dropped, as the data behind them is gone."""
        if not quiet:
            print(f"no checkpoint in {self.path} yet: starting from the beginning", file=sys.stderr)
        self.resume_progress(0)

    def load_checkpoint(self, load: Callable[[Path], T]) -> T | None:
        """``load(folder)`` on the newest usable checkpoint; None when there is none.

        A checkpoint whose files are missing or damaged (``load`` raises
        :class:`CheckpointError`) is passed over for the one before, with a line saying
        which file and why. Other errors (e.g. changed settings) end the resume.

        Raises:
            CheckpointError: checkpoints exist but none is usable; every reason named.
        """
        problems = []
        for path in self.checkpoints():
            if not path.exists():
                continue
            try:
                result = load(path)
            except CheckpointError as err:
                problems.append(str(err))
                continue
            if problems:  # a warning, not progress: printed also when quiet
                print(f"{problems[-1]}; using {path.name} instead", file=sys.stderr)
            return result
        if problems:
            raise CheckpointError("no usable checkpoint: " + "; ".join(problems))
        return None

    def write_json(self, name: str, data: dict[str, Any]) -> Path:
        """Write ``data`` as pretty JSON to ``name`` in the folder."""
        self._ensure()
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
        file instead of starting a new one.

        A ``summary.json`` already there (a finished run continued to a larger budget)
        is removed: the run is unfinished until it writes its summary again, and a sweep
        or a script that reads a summary as "finished" must not take the old one for the
        new run's if this one is stopped."""
        (self.path / "summary.json").unlink(missing_ok=True)
        out = self.path / "progress.csv"
        if not out.exists():
            return
        with out.open(newline="") as f:
            lines = list(csv.reader(f))
        if not lines:
            return
        header, body = lines[0], lines[1 : rows + 1]
        tmp = out.with_suffix(".csv.tmp")  # a kill mid-rewrite must not leave a cut file
        with tmp.open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(header)
            writer.writerows(body)
        os.replace(tmp, out)
        self._progress_fields, self._rows = header, len(body)

    def append_progress(self, row: dict[str, Any], step: int | None = None) -> None:
        """Append one row (one episode or evaluation) to ``progress.csv``.

        Args:
            row: the row; its keys must be the same on every call.
            step: the TensorBoard step (the row's number by default).
        """
        self._ensure()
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
