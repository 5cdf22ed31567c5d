"""Learned reward and termination: accurate on held-out data, used by PETS and MBPO, resumable."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mbplan.agents import MBPO, PETS, MBPOConfig, PETSConfig
from mbplan.cli import main
from mbplan.models.learned_task import LearnedTask
from mbplan.tasks import make_task


def _random_transitions(task, n, seed=0):
    env = task.make_env()
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in ("obs", "act", "next", "rew", "term")}
    obs, _ = env.reset(seed=seed)
    for _ in range(n):
        a = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
        nxt, r, term, trunc, _ = env.step(a)
        for k, v in zip(rows, (obs, a, nxt, r, term), strict=True):
            rows[k].append(v)
        obs = nxt
        if term or trunc:
            obs, _ = env.reset()
    return [np.asarray(v) for v in rows.values()]


def test_the_learned_reward_matches_a_known_one_on_held_out_transitions():
    task = LearnedTask("Pendulum-v1", base=make_task("Pendulum-v1"), hidden=64, depth=2, seed=0)
    s, a, n, r, d = _random_transitions(task, 1500)
    assert not bool(task.terminated(torch.as_tensor(n[:5])).any())  # nothing ends before a fit
    metrics = task.fit(s[:1200], a[:1200], n[:1200], r[:1200], d[:1200])
    assert metrics["reward_r2"] > 0.98
    # and on transitions it never saw, against Pendulum's own torch reward
    known = make_task("Pendulum-v1")
    x, u, nx = (torch.as_tensor(v[1200:]) for v in (s, a, n))
    err = (task.cost(x, u, nx) - known.cost(x, u, nx)).abs().mean()
    spread = known.cost(x, u, nx).std()
    assert float(err) < 0.1 * float(spread)
    with pytest.raises(ValueError, match="NaN or inf in the transitions"):
        task.fit(s[:50] * np.nan, a[:50], n[:50], r[:50], d[:50])


def test_the_learned_termination_catches_the_falls_it_has_not_seen():
    task = LearnedTask("InvertedPendulum-v5", base=make_task("InvertedPendulum-v5"), hidden=64, depth=2)
    s, a, n, r, d = _random_transitions(task, 2000)
    assert 50 < d.sum() < 1000
    task.fit(s[:1600], a[:1600], n[:1600], r[:1600], d[:1600])
    guess = task.terminated(torch.as_tensor(n[1600:])).numpy()
    assert (guess == d[1600:]).mean() > 0.97
    assert guess[d[1600:]].mean() > 0.9  # the falls are the rare class: most are caught
    # a fresh copy restored from the state predicts the same
    twin = LearnedTask(
        "InvertedPendulum-v5", base=make_task("InvertedPendulum-v5"), hidden=64, depth=2, seed=5
    )
    twin.load_state_dict(task.state_dict())
    x, u, nx = (torch.as_tensor(v[:100]) for v in (s, a, n))
    assert torch.equal(twin.cost(x, u, nx), task.cost(x, u, nx))
    assert torch.equal(twin.terminated(nx), task.terminated(nx))
    # under inference mode (the planners' rollouts) the cost's classification is kept for
    # terminated() though such a tensor keeps no version counter
    with torch.inference_mode():
        xi, ui, nxi = x.clone(), u.clone(), nx.clone()
        cost = task.cost(xi, ui, nxi)
        assert task._last_done is not None and task._last_done[0] is nxi
        assert torch.equal(task.terminated(nxi), twin.terminated(nxi)) and task._last_done is None
    assert torch.equal(cost, twin.cost(x, u, nx))


TINY = dict(population=40, iterations=2, particles=4, horizon=5, ensemble_size=2, hidden=16, depth=1,
            epochs=5, max_steps=20, reward="learned")  # fmt: skip


def test_pets_with_a_learned_reward_reports_it_and_resumes_exactly(tmp_path):
    straight = PETS(PETSConfig.for_env("Pendulum-v1", episodes=3, **TINY), tmp_path / "a", quiet=True).train()
    assert "reward_r2" in straight and np.isfinite(straight["reward_r2"])
    # the learned reward is asked step by step (a network may round otherwise with more
    # rows at once); a task's own torch cost a block of steps at a time
    for reward, blocks in (("learned", False), ("task", True)):
        agent = PETS(PETSConfig.for_env("Pendulum-v1", episodes=1, **{**TINY, "reward": reward}),
                     tmp_path / reward, quiet=True)  # fmt: skip
        assert agent.task.cost_blocks is blocks and agent.mpc.rollout.cost_blocks is blocks
    rows = (tmp_path / "a" / "progress.csv").read_text().splitlines()
    assert rows[0].endswith("reward_r2,done_accuracy,done_recall") and len(rows) == 4
    PETS(PETSConfig.for_env("Pendulum-v1", episodes=2, **TINY), tmp_path / "b", quiet=True).train()
    resumed = PETS(PETSConfig.for_env("Pendulum-v1", episodes=3, **TINY), tmp_path / "b", quiet=True)
    out = resumed.train(resume=True)
    assert out["episode_returns"] == straight["episode_returns"]  # the reward network came back too
    with pytest.raises(ValueError, match=r"differ from the checkpoint's: \['reward'\]"):
        PETS(PETSConfig.for_env("Pendulum-v1", episodes=4, **{**TINY, "reward": "task"}), tmp_path / "b",
             quiet=True).train(resume=True)  # fmt: skip


def test_mbpo_rolls_out_with_the_learned_reward_and_termination(tmp_path):
    cfg = MBPOConfig.for_env("InvertedPendulum-v5", total_steps=300, learning_starts=200, eval_every=300,
                             eval_episodes=1, batch_size=32, hidden=(32, 32), model_train_freq=100,
                             epoch_length=100, rollout_batch_size=300, gradient_steps=2, ensemble_size=3,
                             num_elites=2, model_hidden=32, model_depth=2, model_epochs=10,
                             rollout_schedule=(1, 15, 2, 2), reward="learned")  # fmt: skip
    agent = MBPO(cfg, tmp_path / "run", quiet=True)
    assert isinstance(agent.task, LearnedTask)
    summary = agent.train()
    assert np.isfinite(summary["reward_r2"]) and summary["done_accuracy"] > 0.9
    added = agent._rollout()  # one more rollout with the final models; its rows are the newest
    data = agent.model_buffer.get(np.arange(len(agent.model_buffer) - added, len(agent.model_buffer)))
    x, u, nx = (torch.as_tensor(v) for v in (data.obs, data.action, data.next_obs))
    np.testing.assert_allclose(
        data.reward, -agent.task.cost(x, agent.scale_t(u), nx).numpy(), rtol=1e-4, atol=1e-5
    )
    np.testing.assert_array_equal(data.terminated, agent.task.terminated(nx).numpy())
    assert data.terminated.any()  # the learned classifier ends branches inside the model


def test_the_cli_learns_the_reward_of_an_env_mbplan_has_no_task_for(tmp_path):
    args = ["train", "pets", "--env", "MountainCarContinuous-v0", "--episodes", "2", "--population", "20",
            "--iterations", "1", "--horizon", "3", "--particles", "2", "--ensemble-size", "2",
            "--hidden", "16", "--depth", "1", "--epochs", "3", "--max-steps", "20", "--quiet"]  # fmt: skip
    main([*args, "--out", str(tmp_path / "auto")])
    assert json.loads((tmp_path / "auto" / "config.json").read_text())["reward"] == "learned"
    assert "reward_r2" in json.loads((tmp_path / "auto" / "summary.json").read_text())
    with pytest.raises(SystemExit, match="unknown env id 'MountainCarContinuous-v0'.*--reward learned"):
        main([*args, "--out", str(tmp_path / "task"), "--reward", "task"])


def test_the_reward_is_learned_apart_from_its_jump_at_termination():
    """InvertedDoublePendulum's alive bonus (+10 a step) is lost on the step that ends the
    episode; one regression across that jump was worse than a constant inside the regime
    where the episode goes on. Fitted apart, the reward there is learned closely, and a
    transition called terminal gets the terminal ones' mean reward."""
    task = LearnedTask("InvertedDoublePendulum-v5", seed=0)  # an env mbplan has no task for
    s, a, n, r, d = _random_transitions(task, 2500)
    assert 100 < d.sum() < 1000
    task.fit(s[:2000], a[:2000], n[:2000], r[:2000], d[:2000])
    x, u, nx = (torch.as_tensor(v[2000:]) for v in (s, a, n))
    alive = ~d[2000:]
    said_alive = alive & ~task.terminated(nx).numpy()
    err = np.abs(-task.cost(x, u, nx).numpy() - r[2000:])
    assert said_alive.sum() > 0.9 * alive.sum()
    assert err[said_alive].mean() < 0.2 * r[2000:][alive].std()
    # the mean of the terminal rewards it trained on (a tenth of the rows is held out)
    assert task.terminal_reward == pytest.approx(float(r[:2000][d[:2000]].mean()), abs=0.1)
    said_done = task.terminated(nx).numpy()
    assert np.allclose(-task.cost(x, u, nx).numpy()[said_done], task.terminal_reward, atol=1e-5)
    # resumed from its state it predicts the same
    twin = LearnedTask("InvertedDoublePendulum-v5", seed=3)
    twin.load_state_dict(task.state_dict())
    assert torch.equal(twin.cost(x, u, nx), task.cost(x, u, nx))


def test_a_planned_step_runs_the_termination_classifier_once_and_costs_the_same():
    """The rollouts ask for the cost, whose terminal steps need the classifier, and then
    for terminated(next_state) of the same tensor: the answer is kept for that call."""
    from mbplan.models import DynamicsModel, ProbabilisticEnsemble
    from mbplan.rollout import TrajectorySampler

    task = LearnedTask("InvertedPendulum-v5", base=make_task("InvertedPendulum-v5"), hidden=32, depth=2)
    s, a, n, r, d = _random_transitions(task, 800)
    task.fit(s, a, n, r, d)
    assert task.done_trained and task.terminal_reward is not None
    ens = DynamicsModel(ProbabilisticEnsemble(5, 4, num_members=2, hidden=16, depth=1, seed=0), 4, 1)
    ens.fit(s, a, n, epochs=3)
    calls = []
    forward = task.done_model.forward
    task.done_model.forward = lambda z: (calls.append(len(z)), forward(z))[1]
    start = torch.as_tensor(s[0])
    actions = torch.rand(10, 6, 1, generator=torch.Generator().manual_seed(1)) * 6 - 3
    for blocks in (False, True):
        calls.clear()
        sampler = TrajectorySampler(ens, task.cost, terminated=task.terminated, num_particles=3, seed=0,
                                    cost_blocks=blocks)  # fmt: skip
        costs = sampler.particle_costs(start, actions)
        if blocks:  # one classification of every step's rows (grouped by member, padded), not two
            assert len(calls) == 1 and calls[0] % 6 == 0 and calls[0] >= 6 * 30
        else:  # one classification of the 10 x 3 particles per step, not two
            assert calls == [30] * 6
        # the same costs as a task that classifies twice
        twice = TrajectorySampler(ens, task.cost, terminated=lambda x: forward_done(task, x), num_particles=3,
                                  seed=0, cost_blocks=blocks)  # fmt: skip
        assert torch.equal(twice.particle_costs(start, actions), costs)
    # an in-place change of the tensor since the cost is not answered from the kept one
    x = torch.as_tensor(n[:20]).clone()
    stale = forward_done(task, x)
    task.cost(torch.as_tensor(s[:20]), torch.as_tensor(a[:20]), x)
    x.mul_(100.0)  # far outside the data: the classifier's answer changes
    fresh = task.terminated(x)
    assert torch.equal(fresh, forward_done(task, x)) and not torch.equal(fresh, stale)


def forward_done(task, x):
    """The classifier's own answer, never the kept one."""
    task._last_done = None
    return task.terminated(x)
