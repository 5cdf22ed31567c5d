"""Sweeps: one ``mbplan`` command over seeds and settings, each run its own run folder.

A sweep is an entry point over ordinary runs, not a new kind of run: run ``i`` is the
command with ``--seed S`` and the swept settings appended, writing into
``DIR/runs/<setting=value,...>/seed=S``. So resume and reporting come from the runs:

- a run whose folder holds ``summary.json`` is finished and is never run again;
- an unfinished run of a ``train`` command is continued with ``--resume`` (from its
  checkpoint); an unfinished ``plan`` run has none, and starts over;
- a run that fails is reported with its error's last line and does not stop the others.

The local backend runs ``workers`` processes at a time with ``threads`` torch threads
each, ``workers x threads <= cores`` (two torch processes that each take both cores
slow each other down many times over). Each worker is ended with SIGTERM when the
sweep dies, so a killed sweep leaves no orphan writing into its folders. The finished
runs are gathered into ``sweep.csv``, ``sweep.md`` and ``curves.png`` (mean and a 95%
bootstrap band over seeds per setting, and the interquartile mean with five seeds or
more, as rliable recommends); :func:`report` redraws them.
"""

from __future__ import annotations

import csv
import ctypes
import fcntl
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

#: Where the runs run (:attr:`Sweep.backend`).
BACKENDS = ("local", "ray")

#: progress.csv columns, in the order a curve takes them: (x, y).
X_COLUMNS = ("env_steps", "episode", "trial")
Y_COLUMNS = ("eval_return", "episode_return", "env_return")


class SweepError(ValueError):
    """A sweep that cannot start; the message says why."""


@dataclass(frozen=True)
class Run:
    """One run of a sweep.

    Attributes:
        settings: the swept settings, ``{name: value}`` (strings as given).
        seed: the run's ``--seed``.
        path: its run folder.
    """

    settings: tuple[tuple[str, str], ...]
    seed: int
    path: Path

    @property
    def label(self) -> str:
        """``name=value,...`` of the swept settings (``default`` when none are swept)."""
        return ",".join(f"{k}={v}" for k, v in self.settings) or "default"

    def argv(self, command: Sequence[str]) -> list[str]:
        """The command line of this run (later options win over the command's own); a
        value ``true`` or ``false`` is a switch, ``--name`` or ``--no-name``."""
        extra: list[str] = []
        for k, v in self.settings:
            flag = k.replace("_", "-")
            if v.lower() in ("true", "false"):
                extra.append(f"--{flag}" if v.lower() == "true" else f"--no-{flag}")
            else:
                extra += [f"--{flag}", v]
        return [*command, *extra, "--seed", str(self.seed), "--out", str(self.path), "--quiet"]


@dataclass
class Outcome:
    """What became of a run: ``status`` is ``finished``, ``skipped`` (finished before)
    or ``failed`` (with ``error``, the last line it printed)."""

    run: Run
    status: str
    error: str = ""
    wall_s: float = 0.0


def parse_sets(sets: Sequence[str]) -> list[tuple[str, list[str]]]:
    """``["horizon=15,25", "planner=cem,icem"]`` as ``[("horizon", ["15", "25"]), ...]``.

    Raises:
        SweepError: an entry without ``=`` or without values, or a name given twice.
    """
    out: list[tuple[str, list[str]]] = []
    for text in sets:
        name, sep, values = text.partition("=")
        name = name.strip().lstrip("-").replace("-", "_")
        vals = [v.strip() for v in values.split(",") if v.strip()]
        if not sep or not name or not vals:
            raise SweepError(f"--set needs NAME=V1,V2,..., got {text!r}")
        if name in (n for n, _ in out):
            raise SweepError(f"--set {name} is given twice")
        if name in ("seed", "out"):
            raise SweepError(f"--set {name}: {name} is the sweep's own (use --seeds, --out)")
        out.append((name, vals))
    return out


def grid(out: Path, seeds: Sequence[int], sets: Sequence[tuple[str, list[str]]]) -> list[Run]:
    """Every combination of the settings, each with every seed (settings outermost)."""
    names = [n for n, _ in sets]
    runs = []
    for values in itertools.product(*(v for _, v in sets)):
        settings = tuple(zip(names, values, strict=True))
        label = ",".join(f"{k}={v}" for k, v in settings) or "default"
        for seed in seeds:
            runs.append(Run(settings, int(seed), out / "runs" / label / f"seed={seed}"))
    return runs


#: Checks one run's command line, raising :class:`ValueError` with the reason (the
#: command line's parser, given by ``mbplan sweep``; the sweep itself knows no commands).
Validator = Callable[[list[str]], None]


def check_command(command: Sequence[str], runs: Sequence[Run], validate: Validator | None = None) -> None:
    """Refuse a command (or a swept value) that ``validate`` refuses, before any run.

    Raises:
        SweepError: naming the run's settings and the validator's complaint.
    """
    if not command or command[0] not in ("plan", "train"):
        raise SweepError(
            "the command after -- must be `plan ...` or `train ALGO ...` (without --out, --seed)"
        )
    if any(a in ("--out", "--seed", "--resume") for a in command):
        raise SweepError("the command after -- takes no --out, --seed or --resume: the sweep sets them")
    if validate is None:
        return
    for run in runs:
        try:
            validate(run.argv(command))
        except ValueError as err:
            raise SweepError(f"{run.label}: {err}") from None


#: Set by a sweep for each run's process: the pid of the sweep that started it.
PARENT_ENV = "MBPLAN_SWEEP_PID"


def die_with_parent() -> None:
    """In a run started by a sweep: have SIGTERM sent when the sweep dies (Linux).

    Called by the run's own ``mbplan`` at its start, not in a ``preexec_fn``: code run
    between fork and exec in a process with threads (the sweep's worker threads, a video
    encoder's) can deadlock on a lock another thread held at the fork, and did (a child
    stuck before exec). A sweep that died before the call is seen by the parent pid.
    """
    parent = os.environ.get(PARENT_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        return
    if os.getppid() != int(parent):  # the sweep was gone before the call
        os.kill(os.getpid(), signal.SIGTERM)


def run_one(run: Run, command: Sequence[str], threads: int) -> Outcome:
    """Run (or continue) one run in a process of its own with ``threads`` torch threads.

    A lock beside the run folder, held by the run's process too, makes a second start
    of the run (a sweep started again, a Ray retry) wait until an earlier process of
    it, orphaned and writing its last checkpoint, has exited.
    """
    run.path.parent.mkdir(parents=True, exist_ok=True)
    with open(run.path.parent / f"{run.path.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return _run_locked(run, command, threads, lock.fileno())


def _run_locked(run: Run, command: Sequence[str], threads: int, lock_fd: int) -> Outcome:
    if (run.path / "summary.json").exists():
        return Outcome(run, "skipped")
    argv = run.argv(command)
    if (run.path / "run.json").exists():
        if command[0] == "train":
            argv.append("--resume")
        else:  # a plan run has no checkpoint: it starts over
            for f in sorted(run.path.rglob("*"), reverse=True):
                f.rmdir() if f.is_dir() else f.unlink()
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads),
           PARENT_ENV: str(os.getpid())}  # fmt: skip
    t0 = time.perf_counter()
    # the run folder holds the run's own files only (the run-folder rule); its output goes beside it
    with open(run.path.parent / f"{run.path.name}.log", "a") as log:
        proc = subprocess.run(
            [sys.executable, "-m", "mbplan.cli", *argv],
            stdout=log,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            pass_fds=(lock_fd,),
        )
        log.write(proc.stderr)
    wall = time.perf_counter() - t0
    if proc.returncode != 0 or not (run.path / "summary.json").exists():
        lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
        return Outcome(run, "failed", lines[-1] if lines else f"exit status {proc.returncode}", wall)
    return Outcome(run, "finished", wall_s=wall)


def split_cores(workers: int | None, threads: int | None, cores: int | None = None) -> tuple[int, int]:
    """``(workers, threads)`` with ``workers x threads <= cores`` (one thread per worker by default).

    Raises:
        SweepError: a split that oversubscribes the cores.
    """
    cores = cores or os.cpu_count() or 1
    threads = threads or (max(1, cores // workers) if workers else 1)
    workers = workers or max(1, cores // threads)
    if workers < 1 or threads < 1:
        raise SweepError(f"--workers and --threads must be >= 1, got {workers} and {threads}")
    if workers * threads > cores:
        raise SweepError(
            f"--workers {workers} x --threads {threads} > {cores} cores: the runs would slow each other down"
        )
    return workers, threads


@dataclass
class Sweep:
    """A sweep of ``command`` (an ``mbplan`` command line without ``--out`` and ``--seed``).

    Args:
        command: e.g. ``["train", "pets", "--env", "Pendulum-v1", "--episodes", "3"]``.
        out: the sweep's folder.
        seeds: the seeds of every setting.
        sets: ``NAME=V1,V2`` entries (see :func:`parse_sets`).
        workers: runs at a time (local backend).
        threads: torch threads per run (the CPUs a Ray task declares).
        quiet: no line per run and no bar.
        backend: ``"local"`` (processes on this machine) or ``"ray"``.
        address: the Ray cluster to join (None: start a local Ray instance).
        gpus: GPUs each Ray task declares (a run with ``--device cuda`` needs one).
        validate: checks each run's command line before any run starts (``mbplan sweep``
            gives the command line's parser); None: each run's own start checks it.
    """

    command: list[str]
    out: Path
    seeds: list[int] = field(default_factory=lambda: [0])
    sets: list[str] = field(default_factory=list)
    workers: int | None = None
    threads: int | None = None
    quiet: bool = False
    backend: str = "local"
    address: str | None = None
    gpus: float = 0.0
    validate: Validator | None = None

    def runs(self) -> list[Run]:
        """Every run of the sweep, each command line checked by :attr:`validate`."""
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise SweepError(f"--seeds must be distinct and at least one, got {self.seeds}")
        runs = grid(self.out, self.seeds, parse_sets(self.sets))
        check_command(self.command, runs, self.validate)
        return runs

    def run(self, runner: Callable[[Run, Sequence[str], int], Outcome] = run_one) -> list[Outcome]:
        """Run every unfinished run on the backend, then write the report."""
        from tqdm import tqdm

        runs = self.runs()
        if self.backend not in BACKENDS:
            raise SweepError(f"backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.backend == "local":
            workers, threads = split_cores(self.workers, self.threads)
            outcomes_of = _local(runs, self.command, workers, threads, runner)
        else:
            if self.workers is not None:
                raise SweepError("--workers is the local backend's; Ray places runs by --threads and --gpus")
            outcomes_of = _ray(runs, self.command, self.threads or 1, self.gpus, self.address, runner)
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "sweep.json").write_text(
            json.dumps(
                dict(command=self.command, seeds=self.seeds, sets=self.sets, backend=self.backend), indent=2
            )
        )
        outcomes: list[Outcome] = []
        bar = tqdm(total=len(runs), unit="run", disable=self.quiet, leave=False)
        for outcome in outcomes_of:
            outcomes.append(outcome)
            bar.update(1)
            if not self.quiet:
                tail = f": {outcome.error}" if outcome.error else f" in {outcome.wall_s:.0f} s"
                bar.write(
                    f"{outcome.run.label} seed={outcome.run.seed}: {outcome.status}{tail}", file=sys.stderr
                )
        bar.close()
        report(self.out, outcomes)
        return outcomes


Runner = Callable[[Run, Sequence[str], int], Outcome]


def _local(
    runs: Sequence[Run], command: Sequence[str], workers: int, threads: int, runner: Runner
) -> Iterator[Outcome]:
    """The runs' outcomes as they finish, ``workers`` processes at a time."""
    with ThreadPoolExecutor(max_workers=workers) as pool:
        pending: set[Future[Outcome]] = {pool.submit(runner, r, command, threads) for r in runs}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                yield fut.result()


def _ray(
    runs: Sequence[Run],
    command: Sequence[str],
    threads: int,
    gpus: float,
    address: str | None,
    runner: Runner,
) -> Iterator[Outcome]:
    """The runs' outcomes as they finish, each a Ray task with ``threads`` CPUs (and
    ``gpus`` GPUs) declared; a task whose worker dies is retried, and its run resumes
    from its checkpoint. ``address``: an existing cluster's (``ray://host:10001`` or
    ``auto``); None starts a local Ray instance on this machine's cores."""
    try:
        import ray
    except ImportError:
        raise SweepError("--backend ray needs Ray: pip install 'mbplan[ray]'") from None
    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=False, include_dashboard=False)
    task = ray.remote(num_cpus=threads, num_gpus=gpus, max_retries=3, retry_exceptions=False)(runner)
    refs = {task.remote(r, list(command), threads): r for r in runs}
    while refs:
        done, _ = ray.wait(list(refs), num_returns=1)
        for ref in done:
            run = refs.pop(ref)
            try:
                yield ray.get(ref)
            except Exception as err:  # the task failed past its retries
                yield Outcome(run, "failed", f"{type(err).__name__}: {str(err).strip().splitlines()[-1]}")


def _read_curve(path: Path) -> tuple[np.ndarray, np.ndarray, str, str] | None:
    """``(x, y, x name, y name)`` of a run's ``progress.csv`` (None without such columns)."""
    try:
        rows = list(csv.DictReader((path / "progress.csv").open()))
    except OSError:
        return None
    if not rows:
        return None
    xs = next((c for c in X_COLUMNS if c in rows[0]), None)
    ys = next((c for c in Y_COLUMNS if c in rows[0]), None)
    if xs is None or ys is None:
        return None
    return np.array([float(r[xs]) for r in rows]), np.array([float(r[ys]) for r in rows]), xs, ys


def bootstrap_ci(values: np.ndarray, seed: int = 0, reps: int = 2000) -> tuple[float, float]:
    """95% percentile-bootstrap interval of the mean of ``values`` (``(n,)``)."""
    if len(values) < 2:
        return float(values.mean()), float(values.mean())
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), (reps, len(values)))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% (Agarwal et al. 2021)."""
    v = np.sort(values)
    n = len(v)
    return float(v[n // 4 : n - n // 4].mean())


def report(out: Path, outcomes: Sequence[Outcome] | None = None) -> list[dict[str, Any]]:
    """Gather the sweep's finished runs into ``sweep.csv``, ``sweep.md`` and ``curves.png``.

    Args:
        out: the sweep's folder.
        outcomes: what the sweep just did (failures are listed); None reads the folder.

    Returns:
        The rows of ``sweep.csv``.
    """
    failed = {(o.run.label, o.run.seed): o.error for o in outcomes or [] if o.status == "failed"}
    rows: list[dict[str, Any]] = []
    for summary_path in sorted((out / "runs").glob("*/seed=*/summary.json")):
        run_dir = summary_path.parent
        summary = json.loads(summary_path.read_text())
        ret = summary.get("final_return", summary.get("mean_return", math.nan))
        rows.append(
            dict(
                setting=run_dir.parent.name,
                **_settings_of(run_dir.parent.name),
                seed=int(run_dir.name.split("=", 1)[1]),
                final_return=ret,
                best_return=summary.get("best_return", ret),
                env_steps=summary.get("env_steps", math.nan),
                wall_s=summary.get("wall_s", math.nan),
                status="finished",
            )
        )
    for (label, seed), error in sorted(failed.items()):
        rows.append(dict(setting=label, **_settings_of(label), seed=seed, final_return=math.nan,
                         best_return=math.nan, env_steps=math.nan, wall_s=math.nan,
                         status=f"failed: {error}"))  # fmt: skip
    if not rows:
        return rows
    with (out / "sweep.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]), restval="")
        writer.writeheader()
        writer.writerows(rows)
    _write_table(out, rows)
    _plot_curves(out, sorted({r["setting"] for r in rows if r["status"] == "finished"}))
    return rows


def _settings_of(label: str) -> dict[str, str]:
    """``{"horizon": "15", ...}`` of a run folder's label (none for ``default``)."""
    if label == "default":
        return {}
    return dict(part.partition("=")[::2] for part in label.split(","))


def _write_table(out: Path, rows: list[dict[str, Any]]) -> None:
    lines = [
        "| setting | seeds | final return, mean [95% CI] | IQM | best, mean | env steps | wall s, mean |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for setting in sorted({r["setting"] for r in rows}):
        done = [r for r in rows if r["setting"] == setting and r["status"] == "finished"]
        fails = sum(r["setting"] == setting and r["status"] != "finished" for r in rows)
        if not done:
            lines.append(f"| {setting} | 0 ({fails} failed) | | | | | |")
            continue
        final = np.array([r["final_return"] for r in done], dtype=float)
        lo, hi = bootstrap_ci(final)
        seeds = f"{len(done)}" + (f" ({fails} failed)" if fails else "")
        lines.append(
            f"| {setting} | {seeds} | {final.mean():.1f} [{lo:.1f}, {hi:.1f}] | "
            f"{f'{iqm(final):.1f}' if len(final) >= 5 else '— (< 5 seeds)'} | "
            f"{np.mean([r['best_return'] for r in done]):.1f} | "
            f"{np.mean([r['env_steps'] for r in done]):.0f} | "
            f"{np.mean([r['wall_s'] for r in done]):.0f} |"
        )
    (out / "sweep.md").write_text("\n".join(lines) + "\n")


def _plot_curves(out: Path, settings: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    drawn, names = False, ("", "")
    for setting in settings:
        folders = sorted(d for d in (out / "runs" / setting).glob("seed=*") if d.is_dir())
        curves = [c for d in folders if (c := _read_curve(d))]
        if not curves:
            continue
        n = min(len(c[1]) for c in curves)  # the steps every seed reached
        x, ys = curves[0][0][:n], np.stack([c[1][:n] for c in curves])
        names = curves[0][2], curves[0][3]
        mean = ys.mean(axis=0)
        band = np.array([bootstrap_ci(ys[:, i]) for i in range(n)])
        (line,) = ax.plot(x, mean, label=f"{setting} (n={len(curves)})")
        ax.fill_between(x, band[:, 0], band[:, 1], color=line.get_color(), alpha=0.2)
        if len(curves) >= 5:
            ax.plot(x, [iqm(ys[:, i]) for i in range(n)], "--", color=line.get_color(), lw=1)
        drawn = True
    if drawn:
        ax.set_xlabel(names[0].replace("_", " "))
        ax.set_ylabel(names[1].replace("_", " "))
        ax.set_title("mean over seeds, 95% bootstrap band (dashed: IQM, n >= 5)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "curves.png", dpi=110)
    plt.close(fig)
