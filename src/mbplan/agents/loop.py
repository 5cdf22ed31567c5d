"""The run loop every training agent shares.

An agent is a :class:`RunLoop` that supplies its own steps; the loop does what every
learning run does, the same way for all of them::

    claim the run folder (RunDir.claim)
    resume from the newest usable checkpoint, or start over
    write config.json, say what the auto settings chose
    with SIGINT and SIGTERM caught:
        begin()                                 # the agent: e.g. the env's first reset
        while not finished():
            step()                              # the agent: one unit of work
            a row it logged -> progress.csv (and TensorBoard), its line, a checkpoint
    summary() + the speed choices and the CPU -> summary.json; the videos joined

An agent implements :meth:`~RunLoop.finished`, :meth:`~RunLoop.step`,
:meth:`~RunLoop.checkpoint_state`, :meth:`~RunLoop.restore_checkpoint`,
:meth:`~RunLoop.progress_rows`, :meth:`~RunLoop.progress_text`,
:meth:`~RunLoop.play_episodes` (what ``mbplan eval`` plays) and
:meth:`~RunLoop.summary`, and calls :meth:`~RunLoop.log` when a unit ends in a row of
``progress.csv`` (an episode, an evaluation, a trial): the row is written, then a
checkpoint that holds it, so a kill between the two replays the unit and rewrites its
row instead of losing it. An agent whose ``task`` is a
:class:`~mbplan.models.learned_task.LearnedTask` has its learned reward and
termination checkpointed with it.

A stop signal is only noted; what it does to the unit in progress is the agent's
:attr:`~RunLoop.on_stop`:

- ``"checkpoint"`` (PETS, SAC, MBPO, value-guided MPC): the unit stops at its next safe
  point (the loop's check between units, and :meth:`~RunLoop.check_stop` inside a long
  unit, e.g. between an episode's steps), and a checkpoint is written with everything
  collected so far;
- ``"drop"`` (PILCO, whose unit is minutes of optimisation that cannot be stopped
  half-way and continued): the unit is abandoned at once and the checkpoint after the
  last whole unit stands. A signal that arrives while a row and its checkpoint are
  being written waits until they are.

Either way one line says what was kept, and :class:`KeyboardInterrupt` ends the run
(the command line exits 130).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from types import FrameType
from typing import Any, ClassVar

from tqdm import tqdm

from mbplan.agents.evaluation import Episode
from mbplan.models.learned_task import LearnedTask
from mbplan.runs import (
    RunDir,
    RunError,
    changed_settings,
    check_command,
    load_state,
    mbplan_version,
    save_state,
)
from mbplan.runs import stop_signals as _stop_signals
from mbplan.speed import Choice, announce, cpu_description
from mbplan.speed import lines as speed_lines
from mbplan.video import EpisodeVideos, env_fps

#: What a stop signal does to the unit of work in progress (see the module docstring).
ON_STOP = ("checkpoint", "drop")


class StopRun(BaseException):
    """A stop signal reached a safe point (or, for ``on_stop="drop"``, arrived).

    A :class:`BaseException`, as :class:`KeyboardInterrupt` is: code inside a unit that
    catches :class:`Exception` must not swallow it."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"signal {signum}")
        self.signum = signum


class RunLoop(ABC):
    """A training run: the shared loop, checkpoints and run files (see the module docstring).

    Args:
        config: the run's settings (a dataclass, written to ``config.json``).
        out: the run folder.
        quiet: no progress bar and no per-row lines.
        speed: the auto settings this machine settled (:mod:`mbplan.speed`), said at the
            start and recorded in the summary.
    """

    #: The agent's name: ``mbplan train NAME``, and its key in the agent registry.
    name: ClassVar[str]
    #: The config dataclass of the agent's settings.
    config_class: ClassVar[type]
    #: One line saying what the agent does (``mbplan train --help``).
    help: ClassVar[str] = ""
    #: The name in figures and plots (the registry name by default).
    label: ClassVar[str] = ""
    #: Settings a resume may change (a longer run, another device, ...).
    FREE_SETTINGS: ClassVar[tuple[str, ...]] = ()
    #: Settings added after checkpoints were written, with the value their code had.
    LEGACY_SETTINGS: ClassVar[dict[str, Any]] = {}
    #: Auto settings a resume keeps as the run chose them when they are left to auto.
    KEPT_CHOICES: ClassVar[tuple[str, ...]] = ()
    #: What a stop signal does to the unit in progress (:data:`ON_STOP`).
    on_stop: ClassVar[str] = "checkpoint"
    #: The progress bar's unit (None: lines only).
    bar_unit: ClassVar[str | None] = None
    #: Command-line defaults where they differ from the config's (``--reward auto``).
    cli_defaults: ClassVar[dict[str, Any]] = {}
    #: Whether :meth:`play_episodes` takes ``num_envs`` (``mbplan eval --num-envs``):
    #: episodes played many at a time over Gymnasium's vector envs.
    plays_vector_envs: ClassVar[bool] = False

    def __init_subclass__(
        cls,
        *,
        name: str | None = None,
        config: type | None = None,
        label: str | None = None,
        help: str | None = None,  # noqa: A002 - the registry's word, as argparse's
        **kwargs: Any,
    ) -> None:
        """An agent declares itself in its class line:
        ``class PETS(RunLoop, name="pets", config=PETSConfig, help="...")``."""
        super().__init_subclass__(**kwargs)
        if cls.on_stop not in ON_STOP:
            raise TypeError(
                f"{cls.__qualname__}.on_stop must be one of {', '.join(ON_STOP)}, got {cls.on_stop!r}"
            )
        for attr, value in (("name", name), ("config_class", config), ("label", label), ("help", help)):
            if value is not None:
                setattr(cls, attr, value)
        if name is not None and label is None:
            cls.label = name

    def __init__(
        self, config: Any, out: str | Path, quiet: bool = False, speed: dict[str, Choice[Any]] | None = None
    ) -> None:
        self.config = config
        self.quiet = quiet
        self.run = RunDir(out, tensorboard=bool(getattr(config, "tensorboard", False)))
        self.speed: dict[str, Choice[Any]] = speed if speed is not None else {}
        self.videos: EpisodeVideos | None = None
        self.wall_s = 0.0
        self._t0 = time.perf_counter()
        self._signal: int | None = None
        self._writing = False
        self._row: tuple[dict[str, Any], int | None, str | None] | None = None
        self._bar: Any = None

    @property
    def command(self) -> str:
        """The command whose runs this agent writes and resumes (``run.json``, checkpoints)."""
        return f"train {self.name}"

    # ------------------------------------------------------------ the agent's part
    @abstractmethod
    def finished(self) -> bool:
        """Whether the run has done all its units."""

    @abstractmethod
    def step(self) -> None:
        """One unit of work (an episode, an env step, a trial); :meth:`log` its row if it ends one."""

    @abstractmethod
    def checkpoint_state(self, folder: Path) -> dict[str, Any]:
        """What the checkpoint holds besides the command and config: plain data (tensors,
        arrays, numbers); large parts may be written as files into ``folder``."""

    def read_checkpoint_files(self, folder: Path, state: dict[str, Any]) -> Any:
        """Read the files :meth:`checkpoint_state` wrote, before anything is restored
        (raising :class:`~mbplan.runs.CheckpointError` when one is damaged); None by default."""
        return None

    @abstractmethod
    def restore_checkpoint(self, state: dict[str, Any], files: Any) -> None:
        """Put back what :meth:`checkpoint_state` saved (``files``: what
        :meth:`read_checkpoint_files` read)."""

    @abstractmethod
    def progress_rows(self) -> int:
        """Rows of ``progress.csv`` the agent's state holds (one per episode, evaluation, trial)."""

    @abstractmethod
    def progress_text(self) -> str:
        """How far the run is, for people: e.g. ``"3 episodes, 150 transitions"``."""

    @abstractmethod
    def play_episodes(self, episodes: int, seed: int | None = None) -> Iterator[Episode]:
        """``episodes`` episodes of the controller as it stands, each played as the iterator
        is advanced, from the starts ``seed, seed + 1, ...`` (the agent's evaluation starts
        when None); nothing is stored (``mbplan eval``)."""

    @abstractmethod
    def summary(self) -> dict[str, Any]:
        """The run's final figures (and its final plots); the loop adds the speed choices and CPU."""

    @classmethod
    def report(cls, summary: dict[str, Any]) -> str:
        """The line ``mbplan train`` prints at the end, from the summary."""
        final = summary.get("final_return")
        return f"final return {final:.1f}" if isinstance(final, int | float) else "finished"

    def begin(self) -> None:  # noqa: B027 - optional hook
        """Runs once inside the signal handlers, before the first unit (e.g. the env's first reset)."""

    def apply_choice(self, name: str, value: Any) -> None:  # noqa: B027 - optional hook
        """Switch the agent's parts to a :attr:`KEPT_CHOICES` setting the resumed run chose."""

    def video_fps(self) -> float:
        """The frame rate the joined learning video plays at."""
        return env_fps(getattr(self, "env"))  # noqa: B009 - every agent with videos has an env

    def bar_total(self) -> int:
        """The progress bar's total (with :attr:`bar_unit`)."""
        raise NotImplementedError

    def bar_done(self) -> int:
        """The progress bar's count now (with :attr:`bar_unit`)."""
        raise NotImplementedError

    # ----------------------------------------------------------- what steps call
    def log(self, row: dict[str, Any], step: int | None = None, line: str | None = None) -> None:
        """The unit ends in ``row``: after :meth:`step`, the loop writes it to
        ``progress.csv`` (TensorBoard step ``step``), prints ``line`` and checkpoints."""
        self._row = (row, step, line)

    def check_stop(self) -> None:
        """Raise :class:`StopRun` if a stop signal has come (a long unit's safe points call it)."""
        if self._signal is not None:
            raise StopRun(self._signal)

    def clock(self) -> float:
        """Seconds the run has trained (over every resume); also kept as ``wall_s``."""
        self.wall_s = time.perf_counter() - self._t0
        return self.wall_s

    def learned_task_figures(self) -> dict[str, float]:
        """The learned reward's and termination's last holdout figures, for rows and the
        summary (none where the agent's ``task`` is a task's own)."""
        task = getattr(self, "task", None)
        return dict(task.metrics) if isinstance(task, LearnedTask) else {}

    def say(self, message: str) -> None:
        """Print ``message`` unless quiet (above the progress bar when there is one)."""
        if self.quiet:
            return
        if self._bar is not None:
            tqdm.write(message)
        else:
            print(message, flush=True)

    # --------------------------------------------------------------- the loop
    def train(self, resume: bool = False) -> dict[str, Any]:
        """Run (or, with ``resume``, continue) to the end; returns the summary it writes."""
        self._signal, self._writing = None, False
        self.run.claim(self.command, resume)
        if resume and not self.load_checkpoint():
            self.run.start_over(self.quiet)
        elif resume:
            self.say(f"resumed at {self.progress_text()}")
        self.run.write_config(dataclasses.asdict(self.config))
        announce(self.speed, self.quiet)
        self._t0 = time.perf_counter() - self.wall_s
        if self.bar_unit is not None:
            self._bar = tqdm(total=self.bar_total(), initial=self.bar_done(), unit=self.bar_unit,
                             disable=self.quiet, leave=False)  # fmt: skip
        try:
            with _stop_signals(self._on_signal):
                try:
                    self.begin()
                    while not self.finished():
                        self.check_stop()
                        self.step()
                        self._end_unit()
                except StopRun as stop:
                    self._stopped(stop.signum)
        finally:
            if self._bar is not None:
                self._bar.close()
                self._bar = None
        self.clock()
        return self._finish()

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self._signal = signum
        if self.on_stop == "drop" and not self._writing:
            raise StopRun(signum)

    def _end_unit(self) -> None:
        """The unit's row, line and checkpoint, a signal held off until they are written."""
        self._writing = True
        try:
            if self._bar is not None:
                self._bar.update(self.bar_done() - self._bar.n)
            if self._row is not None:
                row, step, line = self._row
                self._row = None
                self.run.append_progress(row, step=step)
                self.save_checkpoint()
                if line is not None:
                    self.say(line)
        finally:
            self._writing = False

    def _stopped(self, signum: int) -> None:
        self._writing = True  # a second signal must not cut the checkpoint
        if self.on_stop == "drop":
            kept = f"the unit in progress is dropped; the checkpoint at {self.progress_text()} stands"
        else:
            self.clock()
            self.save_checkpoint()
            kept = f"checkpoint written at {self.progress_text()}"
        print(f"stopped by signal {signum}: {kept}", file=sys.stderr, flush=True)
        raise KeyboardInterrupt(f"signal {signum}") from None

    def _finish(self) -> dict[str, Any]:
        summary = self.summary()
        if self.videos is not None and self.videos.enabled:
            self.videos.join(self.video_fps())
        if self.speed:
            summary["speed"] = speed_lines(self.speed)
        summary["cpu"] = cpu_description()  # which kind of CPU the times were measured on
        self.run.write_summary(summary)
        return summary

    # ------------------------------------------------------------ checkpoints
    def save_checkpoint(self) -> Path:
        """Write everything needed to continue, atomically (a fresh folder, then a swap)."""

        def write(folder: Path) -> None:
            state = self.checkpoint_state(folder)
            task = getattr(self, "task", None)
            if isinstance(task, LearnedTask):  # learned beside the dynamics: part of the agent's state
                state["learned_task"] = task.state_dict()
            header = dict(command=self.command, mbplan_version=mbplan_version(),
                          config=dataclasses.asdict(self.config))  # fmt: skip
            save_state({**header, **state}, folder / "state.pt")

        return self.run.write_checkpoint(write)

    def load_checkpoint(self, *, read_only: bool = False) -> bool:
        """Restore the newest usable checkpoint; returns whether there was one.

        Args:
            read_only: leave the run's files as they are (:func:`~mbplan.agents.load_trained`);
                by default the load is a resume, which trims them to the checkpoint.

        Raises:
            RunError: the checkpoint was written with other settings or by another
                command, or none is usable (each damaged file named).
        """
        return self.run.load_checkpoint(partial(self._load_from, read_only=read_only)) is not None

    def _load_from(self, path: Path, read_only: bool = False) -> bool:
        state = load_state(path / "state.pt")
        check_command(state, self.command, path)
        self._check_settings(state["config"])
        files = self.read_checkpoint_files(path, state)
        self.restore_checkpoint(state, files)
        task = getattr(self, "task", None)
        if isinstance(task, LearnedTask):
            task.load_state_dict(state["learned_task"])
        if not read_only:
            self.run.resume_progress(self.progress_rows())
        return True

    def _check_settings(self, saved: dict[str, Any]) -> None:
        """Refuse a resume with other settings; auto choices left to auto keep the run's."""
        mine = dataclasses.asdict(self.config)
        kept = {}
        for name in self.KEPT_CHOICES:
            if not self.speed[name].given:  # left to auto, a resumed run keeps what it chose
                kept[name] = saved.get(name, self.LEGACY_SETTINGS.get(name, mine[name]))
        mine.update(kept)
        diff = changed_settings(saved, mine, free=self.FREE_SETTINGS, legacy=self.LEGACY_SETTINGS)
        if diff:
            raise RunError(f"--resume with changed settings, which differ from the checkpoint's: {diff}")
        for name, value in kept.items():
            if value != getattr(self.config, name):
                self.config = dataclasses.replace(self.config, **{name: value})
                self.apply_choice(name, value)
                self.speed[name] = Choice(value, "auto: as the run was started")
