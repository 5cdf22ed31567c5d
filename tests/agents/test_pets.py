"""PETS: the loop, its checkpoints, and nothing lost across kills."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mbplan.agents import PETS, PETSConfig
from mbplan.buffer import ReplayBuffer

TINY = dict(
    population=40, iterations=2, particles=4, horizon=5, ensemble_size=2, hidden=16, depth=1, epochs=5
)


def tiny_config(**kw):
    return PETSConfig.for_env("Pendulum-v1", **{**TINY, "max_steps": 20, "episodes": 3, **kw})


def test_loop_writes_the_run_directory_and_is_seeded(tmp_path):
    a = PETS(tiny_config(), tmp_path / "a", quiet=True).train()
    b = PETS(tiny_config(), tmp_path / "b", quiet=True).train()
    assert a["episode_returns"] == b["episode_returns"]
    assert a["episodes"] == 3 and a["env_steps"] == 60
    for key in ("final_return", "best_return", "plan_ms_median", "wall_s"):
        assert key in a
    rows = (tmp_path / "a" / "progress.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[0].startswith("episode,episode_return,env_steps,holdout_nll")
    assert (tmp_path / "a" / "learning_curve.png").stat().st_size > 5000
    assert json.loads((tmp_path / "a" / "config.json").read_text())["population"] == 40
    buf = ReplayBuffer.load(tmp_path / "a" / "checkpoint" / "buffer.npz")
    assert len(buf) == 60


def test_evaluation_plays_fixed_seeds_without_collecting(tmp_path):
    agent = PETS(tiny_config(episodes=1), tmp_path / "a", quiet=True)
    agent.train()
    with pytest.raises(ValueError, match="fitted model"):
        agent.evaluate(1)
    agent.config.episodes = 2
    agent.train(resume=True)
    n = len(agent.buffer)
    returns = agent.evaluate(2, seed=5)
    assert len(returns) == 2 and len(agent.buffer) == n
    assert all(np.isfinite(returns)) and returns[0] != returns[1]  # different start states


def test_resume_continues_and_refuses_other_settings(tmp_path):
    out = tmp_path / "run"
    PETS(tiny_config(episodes=2), out, quiet=True).train()
    with pytest.raises(ValueError, match="already holds a `mbplan train"):
        PETS(tiny_config(episodes=3), out, quiet=True).train()
    with pytest.raises(ValueError, match=r"differ from the checkpoint's: \['population'\]"):
        PETS(tiny_config(episodes=3, population=50), out, quiet=True).train(resume=True)
    with pytest.raises(ValueError, match=r"differ from the checkpoint's: \['stop_on'\]"):
        PETS(tiny_config(episodes=3, stop_on="mse"), out, quiet=True).train(resume=True)
    summary = PETS(tiny_config(episodes=3), out, quiet=True).train(resume=True)
    assert summary["episodes"] == 3 and summary["env_steps"] == 60
    # resuming gives what an uninterrupted run gives
    straight = PETS(tiny_config(episodes=3), tmp_path / "straight", quiet=True).train()
    assert summary["episode_returns"] == straight["episode_returns"]


def test_a_finished_run_continued_and_stopped_is_not_left_marked_finished(tmp_path, monkeypatch):
    out = tmp_path / "run"
    PETS(tiny_config(episodes=2), out, quiet=True).train()
    assert (out / "summary.json").exists()

    def stopped(self, ep):
        raise RuntimeError("stopped inside the third episode")

    monkeypatch.setattr(PETS, "_episode", stopped)
    with pytest.raises(RuntimeError, match="stopped inside"):
        PETS(tiny_config(episodes=4), out, quiet=True).train(resume=True)
    # the summary of the 2-episode run no longer says the 4-episode run is finished
    assert not (out / "summary.json").exists()
    monkeypatch.undo()
    summary = PETS(tiny_config(episodes=4), out, quiet=True).train(resume=True)
    assert summary["episodes"] == 4 and json.loads((out / "summary.json").read_text())["episodes"] == 4


def test_halfcheetah_refits_stop_on_the_holdout_mse():
    assert PETSConfig.for_env("HalfCheetah-v5").stop_on == "mse"  # the NLL stopped before vx was learned
    assert PETSConfig.for_env("Pendulum-v1").stop_on == "nll"
    assert PETSConfig.for_env("HalfCheetah-v5", stop_on="nll").stop_on == "nll"


@pytest.mark.parametrize("stop_on", ["mse", "nll"])
def test_the_refits_watch_the_score_the_config_names(tmp_path, monkeypatch, stop_on):
    # a config default alone would pass a loop that ignored it: the refit must get it
    import mbplan.training as training

    seen = []
    real = training.train_ensemble

    def spy(m, x, y, c):
        seen.append((c.stop_on, c.holdout_ratio))
        return real(m, x, y, c)

    monkeypatch.setattr(training, "train_ensemble", spy)
    cfg = PETSConfig.for_env("HalfCheetah-v5", episodes=2, max_steps=5, population=20, iterations=1,
                             particles=2, horizon=3, ensemble_size=2, hidden=8, depth=1, epochs=2,
                             stop_on=stop_on, holdout_ratio=0.25)  # fmt: skip
    PETS(cfg, tmp_path / "run", quiet=True).train()
    assert seen == [(stop_on, 0.25)]  # one refit, after the random episode


def test_the_risk_setting_reaches_the_planners_costs(tmp_path):
    # mean + risk * std of the particles' costs: optimism (< 0) changes the plans, not the random episode
    calm = PETS(tiny_config(episodes=2), tmp_path / "calm", quiet=True).train()
    agent = PETS(tiny_config(episodes=2, risk=-1.0), tmp_path / "bold", quiet=True)
    assert agent.sampler.risk == -1.0
    bold = agent.train()
    assert bold["episode_returns"][0] == calm["episode_returns"][0]
    assert bold["episode_returns"][1] != calm["episode_returns"][1]
    assert json.loads((tmp_path / "bold" / "config.json").read_text())["risk"] == -1.0
    with pytest.raises(ValueError, match=r"differ from the checkpoint's: \['risk'\]"):
        PETS(tiny_config(episodes=3), tmp_path / "bold", quiet=True).train(resume=True)


def _launch(out: Path, episodes: int, max_steps: int = 40) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "mbplan.cli", "train", "pets", "--env", "Pendulum-v1",
           "--episodes", str(episodes), "--population", "40", "--iterations", "2", "--particles", "4",
           "--horizon", "5", "--ensemble-size", "2", "--hidden", "16", "--depth", "1", "--epochs", "5",
           "--max-steps", str(max_steps), "--out", str(out), "--quiet"]  # fmt: skip
    if (out / "checkpoint").exists():
        cmd.append("--resume")
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _wait_for(predicate, proc, timeout=120.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if predicate():
            return
        if proc.poll() is not None:
            raise AssertionError(f"run ended early: {proc.communicate()}")
        time.sleep(0.05)
    raise AssertionError("timed out")


def _episodes_in_checkpoint(out: Path) -> int:
    rows = out / "progress.csv"
    return max(0, len(rows.read_text().splitlines()) - 1) if rows.exists() else 0


@pytest.mark.slow
def test_sigkill_mid_run_then_resume_loses_nothing(tmp_path):
    out = tmp_path / "run"
    proc = _launch(out, episodes=6)
    _wait_for(lambda: _episodes_in_checkpoint(out) >= 2, proc)
    time.sleep(0.3)  # somewhere inside the next episode
    proc.kill()
    proc.wait()
    saved = ReplayBuffer.load(out / "checkpoint" / "buffer.npz")
    n_saved = len(saved)
    assert n_saved >= 80 and n_saved % 40 == 0  # whole episodes only: the kill hit mid-episode
    proc = _launch(out, episodes=6)
    out_, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err.decode()
    final = ReplayBuffer.load(out / "checkpoint" / "buffer.npz")
    assert len(final) == 6 * 40
    for field in ("obs", "action", "next_obs", "reward"):
        np.testing.assert_array_equal(
            getattr(final.get(np.arange(n_saved)), field), getattr(saved.get(), field)
        )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 6 and len(summary["episode_returns"]) == 6
    rows = (out / "progress.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in rows] == list(range(6))


@pytest.mark.slow
def test_sigterm_writes_a_checkpoint_with_the_partial_episode(tmp_path):
    import torch

    out = tmp_path / "run"
    steps = 2000  # long episodes (tens of seconds), so the signal lands inside one
    proc = _launch(out, episodes=50, max_steps=steps)
    _wait_for(lambda: _episodes_in_checkpoint(out) >= 1, proc)
    time.sleep(5.0)  # past the refit (well under a second unloaded), into the steps
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)
    assert proc.returncode == 130
    done = torch.load(out / "checkpoint" / "state.pt", weights_only=False)["episodes_done"]
    buf = ReplayBuffer.load(out / "checkpoint" / "buffer.npz")
    assert done == _episodes_in_checkpoint(out)
    assert len(buf) > steps * done  # the interrupted episode's transitions were kept
    assert not (out / "checkpoint.tmp").exists()


@pytest.mark.slow
def test_pets_learns_to_lift_the_cartpole(tmp_path):
    """A small seeded learning run (about half a minute): the learned model is good for
    something. A pole that never rises costs ~1 per step (return -40); after one
    random episode and five of PETS with a small ensemble and planner, the pole is
    lifted: the last three episodes beat the random one by at least 5.
    """
    config = PETSConfig.for_env(
        "mbplan/CartPoleSwingUp-v0", episodes=6, seed=0, population=200, iterations=3, particles=10,
        horizon=20, hidden=64, depth=2, epochs=50,
    )  # fmt: skip
    returns = PETS(config, tmp_path / "run", quiet=True).train()["episode_returns"]
    assert returns[0] < -39.0  # the random seed episode
    assert np.mean(returns[-3:]) > returns[0] + 5.0, returns


def test_tensorboard_logging_writes_the_episode_scalars(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    PETS(tiny_config(episodes=2, tensorboard=True), tmp_path / "tb", quiet=True).train()
    acc = EventAccumulator(str(tmp_path / "tb" / "tensorboard"))
    acc.Reload()
    returns = acc.Scalars("episode_return")
    assert [e.step for e in returns] == [20, 40]  # logged against env steps
    rows = (tmp_path / "tb" / "progress.csv").read_text().splitlines()[1:]
    assert [float(r.split(",")[1]) for r in rows] == pytest.approx([e.value for e in returns])


def test_pets_runs_on_a_mujoco_env_with_its_termination(tmp_path):
    config = PETSConfig.for_env("InvertedPendulum-v5", **{**TINY, "max_steps": 30, "episodes": 2})
    agent = PETS(config, tmp_path / "ip", quiet=True)
    assert agent.sampler.terminated is not None  # the pole-angle limit is planned with
    summary = agent.train()
    data = agent.buffer.get()
    # reward 1 per upright step, 0 on the step that ends the episode
    assert summary["env_steps"] == len(data.reward) and summary["episodes"] == 2
    np.testing.assert_array_equal(data.reward == 0.0, data.terminated)
