"""MuJoCo's batched rollouts as the model: equal to stepping the env, and safe to misuse."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

from mbplan.models import MujocoSimulator
from mbplan.rollout import RolloutCost, SequenceRolloutCost
from mbplan.tasks import make_task


def stepped_states(env, sim, actions):
    out = []
    for a in actions:
        env.step(a)
        out.append(sim.get_state(env))
    return np.array(out)


@pytest.mark.parametrize("env_id", ["HalfCheetah-v5", "Hopper-v5", "Reacher-v5"])
@pytest.mark.parametrize("nthread", [1, 2])
def test_rollouts_equal_stepping_the_env(env_id, nthread):
    env = gym.make(env_id)
    env.reset(seed=4)
    env.action_space.seed(4)  # the start state was unseeded before, so the test was too
    sim = MujocoSimulator(env, nthread=nthread)
    assert sim.frame_skip == env.unwrapped.frame_skip
    for _ in range(10):  # start mid-motion, contacts included
        env.step(env.action_space.sample())
    start = sim.get_state(env)
    rng = np.random.default_rng(0)
    actions = rng.uniform(env.action_space.low, env.action_space.high, size=(6, 25, sim.nu))
    batch = sim.rollout_numpy(start, actions).copy()
    warm = env.unwrapped.data.qacc_warmstart.copy()
    for i in (0, 5):
        sim.set_state(env, start)
        # The constraint solver's warm start is not part of mjSTATE_FULLPHYSICS; the
        # simulator remembered the env's from get_state and rollouts start from it.
        env.unwrapped.data.qacc_warmstart[:] = warm
        np.testing.assert_allclose(batch[i], stepped_states(env, sim, actions[i]), rtol=0, atol=1e-12)


@pytest.mark.parametrize("env_id", ["HalfCheetah-v5", "Hopper-v5"])
def test_rollouts_repeat_the_envs_own_continuation_from_many_starts(env_id):
    # No state is set back here: the env just goes on from where it stood, its solver
    # warm start included, as it does when MPC plans from the measured state mid-episode.
    env = gym.make(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    sim = MujocoSimulator(env, nthread=1)
    rng = np.random.default_rng(0)
    for _ in range(12):
        for _ in range(7):
            env.step(env.action_space.sample())
        start = sim.get_state(env)
        actions = rng.uniform(-1, 1, size=(2, 25, sim.nu))
        batch = sim.rollout_numpy(start, actions).copy()
        np.testing.assert_allclose(batch[0], stepped_states(env, sim, actions[0]), rtol=0, atol=1e-12)
    # a state the simulator did not read from the env starts the solver cold
    other = sim.get_state(env)
    other[2] += 0.01
    batch = sim.rollout_numpy(other, actions).copy()
    sim.set_state(env, other)
    env.unwrapped.data.qacc_warmstart[:] = 0.0
    np.testing.assert_allclose(batch[1], stepped_states(env, sim, actions[1]), rtol=0, atol=1e-12)


def test_step_form_equals_sequence_form_and_costs_agree():
    task = make_task("Hopper-v5")
    env = gym.make(task.env_id)
    env.reset(seed=0)
    sim = MujocoSimulator(env, nthread=2)
    start = torch.from_numpy(sim.get_state(env))
    actions = torch.rand(8, 40, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 2 - 1
    seq = SequenceRolloutCost(sim, task.physics_cost, terminated=task.physics_terminated)
    step = RolloutCost(sim, task.physics_cost, terminated=task.physics_terminated)
    np.testing.assert_allclose(seq(start, actions).numpy(), step(start, actions).numpy(), atol=1e-9)
    # the random pushes topple some hoppers within 40 steps, so masking mattered
    states = sim.rollout_numpy(start, actions)
    done = task.physics_terminated(torch.from_numpy(states.reshape(-1, sim.nstate))).reshape(8, 40)
    assert done.any()


def test_built_from_a_bare_model():
    env = gym.make("InvertedPendulum-v5")
    sim = MujocoSimulator(env.unwrapped.model, frame_skip=2, nthread=1)
    assert sim.nstate == mujoco.mj_stateSize(env.unwrapped.model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    assert sim.dt == pytest.approx(0.04)


def test_bad_input_is_named():
    env = gym.make("InvertedPendulum-v5")
    env.reset(seed=0)
    sim = MujocoSimulator(env, nthread=1)
    s = sim.get_state(env)
    with pytest.raises(ValueError, match=r"actions must have shape \(N, H, nu=1\)"):
        sim.rollout_numpy(s, np.zeros((4, 3, 2)))
    with pytest.raises(ValueError, match="state must have shape"):
        sim.rollout_numpy(s[:-1], np.zeros((4, 3, 1)))
    bad = s.copy()
    bad[2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        sim.rollout_numpy(bad, np.zeros((4, 3, 1)))
    with pytest.raises(ValueError, match="3 start states for 4"):
        sim.rollout_numpy(np.stack([s] * 3), np.zeros((4, 3, 1)))
    with pytest.raises(TypeError, match="MuJoCo env or an MjModel"):
        MujocoSimulator(gym.make("Pendulum-v1"))
    with pytest.raises(ValueError, match="frame_skip"):
        MujocoSimulator(env, frame_skip=0)
