"""MBPO: the rollout schedule, branched model rollouts, batch mixing, resume, the CLI."""

import json
import math

import numpy as np
import pytest
import torch

from mbplan.agents import MBPO, MBPOConfig
from mbplan.agents.mbpo import rollout_length
from mbplan.cli import main

SMALL = dict(
    total_steps=300,
    learning_starts=100,
    batch_size=32,
    hidden=(32, 32),
    eval_every=150,
    eval_episodes=1,
    model_train_freq=100,
    epoch_length=100,
    rollout_batch_size=400,
    gradient_steps=2,
    ensemble_size=3,
    num_elites=2,
    model_hidden=32,
    model_depth=2,
    model_epochs=20,
    rollout_schedule=(1, 15, 1, 1),
)


def test_rollout_schedule_is_linear_between_its_epochs():
    sched = (20, 100, 1, 15)
    assert [rollout_length(sched, e) for e in (0, 20, 60, 100, 500)] == [1, 1, 8, 15, 15]
    assert rollout_length((1, 15, 1, 1), 7) == 1
    assert rollout_length((5, 5, 2, 4), 5) == 2 and rollout_length((5, 5, 2, 4), 6) == 4


def test_defaults_come_from_the_paper_configs():
    hopper = MBPOConfig.for_env("Hopper-v5")
    assert (hopper.gradient_steps_choice().value, hopper.rollout_schedule, hopper.target_entropy) == (
        20,  # on any machine: Hopper names no other count for a float32 CPU
        (20, 150, 1, 15),
        -1.0,
    )
    assert (hopper.model_train_freq, hopper.rollout_batch_size, hopper.real_ratio) == (250, 100_000, 0.05)
    # the paper's holdout MSE; an improvement counts when over 1%, as in the paper's code
    # the paper's code breaks once 5 epochs since the last update are exceeded: after 6
    assert (hopper.model_patience, hopper.model_stop_on, hopper.model_min_improvement) == (6, "mse", 0.01)
    assert (hopper.model_improvement, hopper.model_max_holdout) == ("member", 5000)
    assert MBPOConfig.for_env("Pendulum-v1").model_improvement == "mean"  # as its figures were measured
    assert MBPOConfig.for_env("Pendulum-v1").model_min_improvement == 0.0  # as its figures were measured
    assert (hopper.ensemble_size, hopper.num_elites, hopper.model_depth, hopper.model_hidden) == (
        7,
        5,
        4,
        200,
    )
    # auto: 20 where the products are fast; the paper's 10 where a CPU multiplies in float32
    ip = MBPOConfig.for_env("InvertedPendulum-v5")
    assert (ip.gradient_steps, ip.float32_gradient_steps) == (None, 10)
    assert hopper.float32_gradient_steps is None
    pendulum = MBPOConfig.for_env("Pendulum-v1", gradient_steps=None)
    assert (pendulum.gradient_steps, pendulum.model_train_freq, pendulum.rollout_schedule) == (
        30,
        100,
        (1, 15, 5, 5),
    )


class _StubModel:
    """Member e moves every state by ``shift * (e + 1)``, with no noise."""

    def __init__(self, shift: np.ndarray) -> None:
        self.shift = torch.as_tensor(shift, dtype=torch.float32)

    def predict(self, state, action):
        e = state.shape[0]
        steps = torch.arange(1, e + 1, dtype=torch.float32).view(e, 1, 1)
        return state + steps * self.shift, torch.zeros_like(state)


def test_each_branch_steps_through_one_random_elite(tmp_path):
    agent = MBPO(MBPOConfig.for_env("Pendulum-v1", **SMALL), tmp_path / "run")
    agent.ensemble._elites = [0, 2]  # member 1 is not an elite and must never be used
    agent.model = _StubModel(np.array([0.0, 0.0, 1.0]))
    obs = torch.zeros(3000, 3)
    obs[:, 0] = 1.0
    act, nxt, reward, done = agent._step_model(obs)
    moved = nxt[:, 2]
    assert set(moved.unique().tolist()) == {1.0, 3.0}  # members 0 and 2: shift x1 and x3
    share = float((moved == 1.0).float().mean())
    assert 0.45 < share < 0.55
    assert act.shape == (3000, 1) and float(act.abs().max()) <= 1.0 and not bool(done.any())
    # the reward is the task's, on the env's action scale (torque = 2 a)
    expected = -(0.1 * obs[:, 2] ** 2 + 0.001 * (2 * act[:, 0]) ** 2)
    assert torch.allclose(reward, expected, atol=1e-6)


def test_rollouts_stop_at_the_tasks_termination(tmp_path):
    cfg = MBPOConfig.for_env("InvertedPendulum-v5", **{**SMALL, "rollout_schedule": (1, 15, 3, 3)})
    agent = MBPO(cfg, tmp_path / "run")
    agent.k = 3
    agent.ensemble._elites = [0]
    agent.model = _StubModel(np.array([0.0, 0.15, 0.0, 0.0]))
    rng = np.random.default_rng(0)
    for _ in range(50):  # real states with the pole within 0.05 rad of upright
        s = np.array([0.0, rng.uniform(-0.05, 0.05), 0.0, 0.0])
        agent.buffer.add(s, [0.0], s, 1.0)
    agent.model_buffer = type(agent.model_buffer)(4, 1, capacity=10_000)
    added = agent._rollout()
    data = agent.model_buffer.get()
    # step 1 stays within 0.2 rad (reward 1); step 2 passes it (terminal, reward 0); no step 3
    assert added == 2 * 400 == len(data)
    assert int(data.terminated.sum()) == 400
    assert np.all(data.reward[data.terminated] == 0.0) and np.all(data.reward[~data.terminated] == 1.0)


def test_the_model_buffer_follows_k_and_keeps_the_newest_rollouts(tmp_path):
    cfg = MBPOConfig.for_env("Pendulum-v1", **{**SMALL, "rollout_schedule": (1, 3, 1, 3), "retain_epochs": 2})
    agent = MBPO(cfg, tmp_path / "run")
    assert agent.model_buffer.capacity == 400 * 1 * 1 * 2  # batch x k x refits per epoch x epochs kept
    for i in range(800):
        agent.model_buffer.add([1.0, 0.0, float(i)], [0.0], [1.0, 0.0, 0.0], 0.0)
    agent.steps = 300  # epoch 2 of learning (the paper's epochs start after the random phase)
    assert agent.epoch == 2.0
    agent._set_rollout_length()
    assert agent.k == 2
    agent.steps = 400  # epoch 3: k = 3
    agent._set_rollout_length()
    assert agent.k == 3 and agent.model_buffer.capacity == 2400
    assert np.array_equal(agent.model_buffer.get().obs[:, 2], np.arange(800))
    agent.steps = 0  # back to k = 1: only the newest 800 fit, the oldest are dropped
    agent.model_buffer.add_batch(*vars(agent.model_buffer.get(np.arange(100))).values())
    agent._set_rollout_length()
    kept = agent.model_buffer.get().obs[:, 2]
    assert (
        agent.k == 1 and len(kept) == 800 and np.array_equal(kept, np.r_[np.arange(100, 800), np.arange(100)])
    )


def test_sac_batches_mix_real_and_model_data_at_the_real_ratio(tmp_path):
    agent = MBPO(
        MBPOConfig.for_env("Pendulum-v1", **{**SMALL, "batch_size": 200, "real_ratio": 0.1}), tmp_path / "r"
    )
    for _ in range(300):
        agent.buffer.add([1.0, 0.0, 0.0], [0.0], [1.0, 0.0, 0.0], -1.0)
        agent.model_buffer.add([1.0, 0.0, 0.0], [0.0], [1.0, 0.0, 0.0], -999.0)
    seen = []
    agent.learner.update = lambda batch: seen.append(batch)  # type: ignore[method-assign]
    agent.steps = agent.config.learning_starts + 1  # not a refit step
    agent._learn()
    assert len(seen) == agent.config.gradient_steps
    for batch in seen:
        assert len(batch) == 200 and int((batch.reward == -1.0).sum()) == 20


def test_seeded_run_writes_its_files_and_resume_equals_an_uninterrupted_run(tmp_path):
    whole = MBPO(MBPOConfig.for_env("Pendulum-v1", **SMALL), tmp_path / "whole", quiet=True).train()
    for key in ("final_return", "env_steps", "wall_s", "s_per_env_step", "model_fits", "rollout_length"):
        assert key in whole
    assert whole["env_steps"] == 300 and whole["model_fits"] == 3 and whole["eval_steps"] == [150, 300]
    assert (tmp_path / "whole" / "learning_curve.png").exists()
    rows = (tmp_path / "whole" / "progress.csv").read_text().splitlines()
    assert "model_holdout_mse" in rows[0] and len(rows) == 3

    first = MBPO(
        MBPOConfig.for_env("Pendulum-v1", **{**SMALL, "total_steps": 150}), tmp_path / "split", quiet=True
    )
    first.train()
    assert len(first.model_buffer) == 400  # one refit's rollouts, kept in the checkpoint
    rest = MBPO(MBPOConfig.for_env("Pendulum-v1", **SMALL), tmp_path / "split", quiet=True)
    summary = rest.train(resume=True)
    assert summary["eval_returns"] == pytest.approx(whole["eval_returns"])
    assert summary["model_holdout_mse"] == pytest.approx(whole["model_holdout_mse"])
    split_rows = (tmp_path / "split" / "progress.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in split_rows] == [r.split(",")[0] for r in rows]  # no row lost
    with pytest.raises(ValueError, match="changed settings"):
        cfg = MBPOConfig.for_env("Pendulum-v1", **{**SMALL, "real_ratio": 0.5})
        MBPO(cfg, tmp_path / "split", quiet=True).train(resume=True)


def test_bad_settings_are_named(tmp_path):
    with pytest.raises(ValueError, match="real_ratio"):
        MBPO(MBPOConfig.for_env("Pendulum-v1", real_ratio=1.5), tmp_path / "a")
    with pytest.raises(ValueError, match="rollout_schedule"):
        MBPO(MBPOConfig.for_env("Pendulum-v1", rollout_schedule=(1, 2, 0, 1)), tmp_path / "b")
    with pytest.raises(ValueError, match="unknown env id"):
        MBPO(MBPOConfig(env="NoSuchEnv-v0"), tmp_path / "c")


def test_cli(tmp_path):
    out = tmp_path / "cli"
    main(["train", "mbpo", "--env", "Pendulum-v1", "--steps", "120", "--learning-starts", "100",
          "--model-train-freq", "100", "--rollout-batch-size", "200", "--gradient-steps", "1",
          "--ensemble-size", "2", "--num-elites", "1", "--model-min-improvement", "0.05",
          "--eval-every", "120", "--eval-episodes", "1", "--out", str(out), "--quiet"])  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert json.loads((out / "config.json").read_text())["model_min_improvement"] == 0.05
    assert (
        summary["env_steps"] == 120 and math.isfinite(summary["final_return"]) and summary["model_fits"] == 1
    )
    with pytest.raises(SystemExit, match="unknown env id"):
        main(["train", "mbpo", "--env", "Nope-v0", "--out", str(tmp_path / "x"), "--quiet"])


@pytest.mark.parametrize("env", ["Hopper-v5", "HalfCheetah-v5"])
def test_runs_on_the_locomotion_envs(tmp_path, env):
    cfg = MBPOConfig.for_env(
        env, **{**SMALL, "total_steps": 200, "eval_every": 200, "rollout_schedule": (0, 1, 2, 2)}
    )
    agent = MBPO(cfg, tmp_path / "run", quiet=True)
    summary = agent.train()
    assert summary["env_steps"] == 200 and math.isfinite(summary["final_return"])
    assert summary["rollout_length"] == 2 and len(agent.model_buffer) > 0
    data = agent.model_buffer.get()
    # model rewards are the task's reward of the predicted transitions
    task_reward = -agent.task.cost(
        torch.as_tensor(data.obs), agent.scale_t(torch.as_tensor(data.action)), torch.as_tensor(data.next_obs)
    )
    assert np.allclose(data.reward, task_reward.numpy(), atol=1e-5)
    if env == "Hopper-v5":  # a barely trained model topples hoppers: those branches end there
        assert data.terminated.any()
        assert np.array_equal(data.terminated, agent.task.terminated(torch.as_tensor(data.next_obs)).numpy())


class _NoisyStub:
    """Member e predicts mean ``state + e + 1`` with variance ``(e + 1)^2 / 100`` per dimension."""

    def predict(self, state, action):
        e = state.shape[0]
        k = torch.arange(1, e + 1, dtype=torch.float32).view(e, 1, 1)
        return state + k, (k / 10) ** 2 * torch.ones_like(state)


def test_each_branch_samples_its_members_gaussian(tmp_path):
    # the branches draw next states from N(mean, var) of their member, not the mean alone
    agent = MBPO(MBPOConfig.for_env("Pendulum-v1", **SMALL), tmp_path / "run")
    agent.ensemble._elites = [0, 2]
    agent.model = _NoisyStub()
    obs = torch.zeros(20_000, 3)
    _, nxt, _, _ = agent._step_model(obs)
    near_one = (nxt[:, 0] - 1).abs() < 0.6  # member 0: mean 1, std 0.1; member 2: mean 3, std 0.3
    one, three = nxt[near_one], nxt[~near_one]
    assert 0.45 < near_one.float().mean() < 0.55
    assert float(one.mean()) == pytest.approx(1.0, abs=0.01) and float(one.std()) == pytest.approx(
        0.1, rel=0.05
    )
    assert float(three.mean()) == pytest.approx(3.0, abs=0.02) and float(three.std()) == pytest.approx(
        0.3, rel=0.05
    )
    # the dimensions draw independent noise
    corr = torch.corrcoef(one.T - one.T.mean(dim=1, keepdim=True))
    assert float((corr - torch.eye(3)).abs().max()) < 0.05
