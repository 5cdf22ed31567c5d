"""The MuJoCo tasks' torch rewards and terminations against the envs' own."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from mbplan.models import MujocoSimulator
from mbplan.tasks import MUJOCO_TASKS, HalfCheetahTask, HopperTask, make_task


def record(task, seed, steps=200, smooth=False):
    """A seeded episode of random actions: observations, physics states, actions, rewards, ends."""
    env = gym.make(task.env_id)
    sim = MujocoSimulator(env, nthread=1)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    observations, states, actions, rewards, ends = [obs], [sim.get_state(env)], [], [], []
    a = np.zeros_like(low)
    for _ in range(steps):
        a = (
            np.clip(0.8 * a + 0.4 * rng.normal(size=a.shape) * high, low, high)
            if smooth
            else env.action_space.sample()
        )
        obs, reward, terminated, truncated, _ = env.step(a)
        observations.append(obs)
        states.append(sim.get_state(env))
        actions.append(a)
        rewards.append(reward)
        ends.append(terminated)
        if terminated or truncated:
            break
    as_t = lambda x: torch.tensor(np.array(x), dtype=torch.float64)  # noqa: E731
    return as_t(observations), as_t(states), as_t(actions), np.array(rewards), np.array(ends)


@pytest.mark.parametrize("cls", MUJOCO_TASKS, ids=lambda c: c.env_id)
def test_physics_cost_is_the_env_reward(cls):
    task = cls()
    for seed in (0, 1):
        _, states, actions, rewards, ends = record(task, seed)
        reward = -task.physics_cost(states[:-1], actions, states[1:]).numpy()
        # Reacher: MuJoCo computes the fingertip a little short of the final state (docstring).
        tol = 5e-3 if task.env_id == "Reacher-v5" else 1e-5
        np.testing.assert_allclose(reward, rewards, atol=tol)
        np.testing.assert_array_equal(task.physics_terminated(states[1:]).numpy(), ends)


@pytest.mark.parametrize("cls", MUJOCO_TASKS, ids=lambda c: c.env_id)
def test_observation_cost_matches_the_env_reward(cls):
    task = cls()
    obs, _, actions, rewards, ends = record(task, 2, smooth=True)
    reward = -task.cost(obs[:-1], actions, obs[1:]).numpy()
    np.testing.assert_array_equal(task.terminated(obs[1:]).numpy(), ends)
    if cls in (HalfCheetahTask, HopperTask):
        # x is not observed: the trapezoid of the two x-velocities stands in for the
        # displacement. Per step within 40% of the reward's spread; over the episode
        # within 5% of the summed |reward|.
        err = reward - rewards
        assert np.sqrt(np.mean(err**2)) < 0.4 * rewards.std()
        assert abs(err.sum()) < 0.05 * np.abs(rewards).sum()
    else:
        np.testing.assert_allclose(reward, rewards, atol=1e-5)


def test_hopper_falls_and_terminates():
    task = make_task("Hopper-v5")
    _, states, actions, _, ends = record(task, 0, steps=1000)
    assert ends[-1] and len(ends) < 1000  # random actions topple the hopper
    assert task.can_terminate


def test_half_cheetah_model_features_take_the_pitch_as_sine_and_cosine():
    task = HalfCheetahTask()
    obs = torch.randn(4, 17, dtype=torch.float64)
    flipped = obs.clone()
    flipped[:, 1] += 2 * np.pi  # one full flip: the same body pose
    feats = task.preprocess(obs)
    assert feats.shape == (4, 18) and task.feature_dim(17) == 18
    torch.testing.assert_close(feats, task.preprocess(flipped))
    torch.testing.assert_close(feats[:, 1], torch.sin(obs[:, 1]))
    torch.testing.assert_close(feats[:, 2], torch.cos(obs[:, 1]))
    torch.testing.assert_close(feats[:, 3:], obs[:, 2:])
    torch.testing.assert_close(feats[:, 0], obs[:, 0])
