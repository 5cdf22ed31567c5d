"""Shared fixtures, and how the suite shares the CPU when pytest-xdist runs it.

``pyproject.toml`` runs the suite on one pytest-xdist worker per CPU. Each worker (and
every process it starts) then computes on one thread: two torch processes that each
use every core slow each other tenfold and more (OpenMP's spinning threads). A test
that times something against a budget takes the ``alone`` fixture and times inside
``with alone():``, which waits for the other workers' running tests to end and keeps
them from starting new ones until it leaves.
"""

import contextlib
import fcntl
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import torch

WORKER = os.environ.get("PYTEST_XDIST_WORKER")
if WORKER:
    for _name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_name] = "1"  # the processes a test starts inherit it
    torch.set_num_threads(1)


class _Room:
    """A fair readers-writer lock across the run's workers, from two ``flock`` files.

    Every test holds the room shared from its setup to its teardown (module fixtures
    included); a timed test gives its share up, takes the turnstile (so no new test
    slips in), waits for the room to empty and holds it alone.
    """

    def __init__(self) -> None:
        run = os.environ.get("PYTEST_XDIST_TESTRUNUID", "solo")
        base = Path(tempfile.gettempdir()) / f"mbplan-tests-{run}"
        self.turnstile = open(base.with_suffix(".turnstile"), "a")  # noqa: SIM115 (held for the session)
        self.room = open(base.with_suffix(".room"), "a")  # noqa: SIM115

    def enter(self) -> None:
        fcntl.flock(self.turnstile, fcntl.LOCK_EX)
        fcntl.flock(self.room, fcntl.LOCK_SH)
        fcntl.flock(self.turnstile, fcntl.LOCK_UN)

    def leave(self) -> None:
        fcntl.flock(self.room, fcntl.LOCK_UN)

    @contextlib.contextmanager
    def alone(self):
        self.leave()  # first, so that two timed tests on two workers cannot wait on each other
        fcntl.flock(self.turnstile, fcntl.LOCK_EX)
        fcntl.flock(self.room, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(self.room, fcntl.LOCK_UN)
            fcntl.flock(self.turnstile, fcntl.LOCK_UN)
            self.enter()


_ROOM = _Room() if WORKER else None


#: The files that take longest (seconds at one thread, measured 2026-12-17), run first.
LONGEST = {
    "tests/test_faults.py": 270,
    "tests/test_sweep.py": 140,
    "tests/test_lab.py": 105,
    "tests/test_examples.py": 100,
    "tests/test_quality.py": 95,
    "tests/agents/test_pets.py": 70,
    "tests/demos/test_demos.py": 60,
}


def pytest_collection_modifyitems(config, items):
    """The longest files first, each file's tests in their order: the workers take whole
    files, so a long file started last would run on alone at the end."""
    items.sort(key=lambda item: -LONGEST.get(item.nodeid.split("::")[0], 0))  # stable


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if _ROOM is None:
        yield
        return
    _ROOM.enter()
    try:
        yield
    finally:
        _ROOM.leave()


@pytest.fixture
def alone():
    """A context manager: inside it no other test of this run computes (with pytest-xdist)."""
    return _ROOM.alone if _ROOM is not None else contextlib.nullcontext


@pytest.fixture(autouse=True)
def _no_python_left_running(monkeypatch):
    """Kill the Python processes a test started and left running (a reference run
    beside a killed one, when an assertion stops the test before it waits for it), so
    that a failure does not slow the rest of the suite or outlive it."""
    started: list[subprocess.Popen] = []
    init = subprocess.Popen.__init__

    def tracked(self, args, *rest, **kwargs):
        init(self, args, *rest, **kwargs)
        if isinstance(args, (list, tuple)) and args and str(args[0]) == sys.executable:
            started.append(self)

    monkeypatch.setattr(subprocess.Popen, "__init__", tracked)
    yield
    for proc in started:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def interval_data(n=300, low=-1.0, high=1.0, noise=0.05, seed=0):
    """``n`` inputs uniform on ``[low, high]`` and targets ``sin(3 x)`` plus Gaussian noise, seeded."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=g) * (high - low) + low
    return x, torch.sin(3 * x) + noise * torch.randn(n, 1, generator=g)


def holdout_member_mse(ens, x, y, seed, n_hold):
    """Each member's normalised MSE ``(E,)`` on the holdout rows ``train_ensemble`` draws with
    ``seed`` (the first ``n_hold`` of ``randperm(n)``), read back from the fitted ensemble."""
    hold = torch.randperm(x.shape[0], generator=torch.Generator().manual_seed(seed))[:n_hold]
    with torch.no_grad():
        mean, _ = ens.predict(x[hold])
        return (((mean - y[hold]) / ens.y_std) ** 2).mean(dim=(1, 2))


def quadratic_objective(target: torch.Tensor):
    """Cost sum_t ||u_t - target_t||^2 for actions (N, H, nu)."""

    def objective(actions: torch.Tensor) -> torch.Tensor:
        return ((actions - target) ** 2).sum(dim=(1, 2))

    return objective


@pytest.fixture
def quad():
    return quadratic_objective
