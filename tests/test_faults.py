"""Fault injection: kills, failed writes and foreign pickles lose nothing and run nothing.

Each agent's tiny run (``tests/fault_driver.py``) is SIGKILLed inside a checkpoint swap
and at seeded random moments, resumed each time, and must end with exactly the
transitions, progress rows and summary of an uninterrupted run of the same seed.
"""

from __future__ import annotations

import csv
import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from mbplan.agents import PETS
from mbplan.buffer import ReplayBuffer
from mbplan.runs import CheckpointError, RunError, load_state
from tests.fault_driver import make_agent

DRIVER = Path(__file__).with_name("fault_driver.py")
ROOT = DRIVER.parent.parent


def _start(agent: str, out: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, str(DRIVER), agent, str(out), *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=ROOT)


def _timing(key: str) -> bool:
    return key.endswith("_s") or "ms" in key or "per_s" in key or "s_per" in key or key == "plot"


def _outcome(out: Path) -> dict:
    """What a run collected and reported, without its timings."""
    state = load_state(out / "checkpoint" / "state.pt")
    got: dict = {}
    for name in ("buffer.npz", "model_buffer.npz"):
        if (out / "checkpoint" / name).exists():
            data = ReplayBuffer.load(out / "checkpoint" / name).get()
            got[name] = {k: v for k, v in vars(data).items()}
    if "inputs" in state:  # PILCO keeps its transitions in the state
        got["inputs"] = np.concatenate(state["inputs"])
        got["targets"] = np.concatenate(state["targets"])
    with (out / "progress.csv").open(newline="") as f:
        got["rows"] = [{k: v for k, v in r.items() if not _timing(k)} for r in csv.DictReader(f)]
    summary = json.loads((out / "summary.json").read_text())
    got["summary"] = {k: v for k, v in summary.items() if not _timing(k)}
    return got


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], dict) and key.endswith(".npz"):
            for field in a[key]:
                np.testing.assert_array_equal(a[key][field], b[key][field], err_msg=f"{key}:{field}")
        elif isinstance(a[key], np.ndarray):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        else:
            assert a[key] == b[key], key


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["pets", "sac", "mbpo", "pilco"])
def test_sigkill_in_the_swap_and_at_random_moments_then_resume_ends_as_an_uninterrupted_run(agent, tmp_path):
    # the uninterrupted reference runs beside the killed one (one thread each, one core each)
    ref = _start(agent, tmp_path / "ref")
    out = tmp_path / "killed"
    # a kill inside the second checkpoint's swap: checkpoint.old is then the newest whole one
    proc = _start(agent, out, "--kill-in-commit", "2")
    proc.communicate(timeout=600)
    assert proc.returncode == -9
    assert not (out / "checkpoint").exists() and (out / "checkpoint.old" / "state.pt").exists()
    # then kills at seeded random moments of the resumed runs, each resumed again
    rng = np.random.default_rng(sum(map(ord, agent)))
    kills = 0
    for _ in range(8):
        proc = _start(agent, out)
        assert proc.stdout is not None
        proc.stdout.readline()  # "ready": imports done, so the kill lands inside the run
        delay, t0 = rng.uniform(0.05, 0.6), time.time()
        while proc.poll() is None and time.time() - t0 < delay:
            time.sleep(0.005)
        if proc.poll() is not None:  # it finished first
            break
        proc.kill()
        proc.communicate()
        kills += 1
        if kills == 3:
            break
    if proc.poll() is None or proc.returncode != 0:
        proc = _start(agent, out)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err.decode()
    assert kills >= 1
    _, err = ref.communicate(timeout=600)
    assert ref.returncode == 0, err.decode()
    _assert_same(_outcome(out), _outcome(tmp_path / "ref"))


def _pets(out: Path, episodes: int = 3) -> PETS:
    agent = make_agent("pets", out)
    agent.config.episodes = episodes
    return agent


def test_a_damaged_checkpoint_is_named_and_the_one_before_is_used(tmp_path, capsys):
    straight = _pets(tmp_path / "straight", 4).train()
    out = tmp_path / "run"
    _pets(out, 3).train()
    assert load_state(out / "checkpoint.old" / "state.pt")["episodes_done"] == 2
    buf = out / "checkpoint" / "buffer.npz"
    buf.write_bytes(buf.read_bytes()[:200])  # truncated, as by a full disk or a bad copy
    summary = _pets(out, 4).train(resume=True)
    err = capsys.readouterr().err
    assert "buffer.npz: damaged" in err and "using checkpoint.old instead" in err
    assert summary["episode_returns"] == straight["episode_returns"]  # episode 3 replayed, as it was
    # both damaged: one line naming each, nothing half restored
    for name in ("checkpoint", "checkpoint.old"):
        (out / name / "state.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=r"no usable checkpoint: .*checkpoint/state.pt: damaged.*"
                       r"checkpoint.old/state.pt: damaged"):  # fmt: skip
        _pets(out, 5).train(resume=True)


def test_a_failed_checkpoint_write_keeps_the_previous_checkpoint_and_says_so(tmp_path, monkeypatch):
    straight = _pets(tmp_path / "straight", 3).train()
    out = tmp_path / "run"
    real_save = ReplayBuffer.save
    calls = {"n": 0}

    def full_disk(self, path):
        calls["n"] += 1
        if calls["n"] == 3:  # the third checkpoint: half a file, then the disk is full
            Path(path).write_bytes(b"PK\x03\x04half")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_save(self, path)

    monkeypatch.setattr(ReplayBuffer, "save", full_disk)
    with pytest.raises(RunError, match=r"writing a checkpoint into .* failed \(No space left on device\); "
                       r"the previous checkpoint is kept"):  # fmt: skip
        _pets(out, 3).train()
    monkeypatch.setattr(ReplayBuffer, "save", real_save)
    assert not (out / "checkpoint.tmp").exists()
    assert load_state(out / "checkpoint" / "state.pt")["episodes_done"] == 2
    assert len(ReplayBuffer.load(out / "checkpoint" / "buffer.npz")) == 2 * 20
    summary = _pets(out, 3).train(resume=True)
    assert summary["episode_returns"] == straight["episode_returns"]


class _Payload:
    """Unpickling this would call ``Path.touch`` on the marker: code from a checkpoint."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_checkpoint_whose_pickle_would_run_code_is_refused_and_the_code_does_not_run(tmp_path):
    out = tmp_path / "run"
    _pets(out, 2).train()
    marker = tmp_path / "pwned"
    state = torch.load(out / "checkpoint" / "state.pt", weights_only=True)
    state["returns"] = _Payload(marker)
    for name in ("checkpoint", "checkpoint.old"):
        torch.save(state, out / name / "state.pt")
    with pytest.raises(CheckpointError, match="refused, its pickle would run code"):
        _pets(out, 3).train(resume=True)
    assert not marker.exists()


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["pets", "sac", "mbpo", "pilco"])
def test_sigint_stops_every_agent_with_a_checkpoint_and_resume_finishes_the_run(agent, tmp_path):
    out = tmp_path / "run"
    # the uninterrupted reference runs beside the interrupted one (one thread each, one core each)
    ref = _start(agent, tmp_path / "ref") if agent != "pets" else None
    proc = _start(agent, out, "--slow")  # sleeps in each step: the signal lands inside the run
    assert proc.stdout is not None
    proc.stdout.readline()  # "ready"
    t0 = time.time()
    while not (out / "checkpoint" / "state.pt").exists():
        assert proc.poll() is None and time.time() - t0 < 300, "ended before its first checkpoint"
        time.sleep(0.01)
    time.sleep(0.1)  # past the first checkpoint, into the run
    t_signal = time.time()
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    assert proc.returncode != 0  # interrupted, not finished
    assert not (out / "summary.json").exists() and not (out / "checkpoint.tmp").exists()
    state = load_state(out / "checkpoint" / "state.pt")
    if agent != "pilco":  # the checkpoint is the signal's (PILCO keeps its last trial's)
        assert (out / "checkpoint" / "state.pt").stat().st_mtime >= t_signal - 0.05
    if agent in ("sac", "mbpo"):  # with the episode in progress, to be continued exactly
        assert state["steps"] > 40 and state["obs"] is not None
    proc = _start(agent, out)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err.decode()
    if agent == "pets":  # PETS keeps the interrupted episode's transitions and replays it
        summary = json.loads((out / "summary.json").read_text())
        assert summary["episodes"] == 4 and len(summary["episode_returns"]) == 4
        return
    assert ref is not None
    _, err = ref.communicate(timeout=600)
    assert ref.returncode == 0, err.decode()
    _assert_same(_outcome(out), _outcome(tmp_path / "ref"))
