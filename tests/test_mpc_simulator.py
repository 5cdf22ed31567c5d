"""MPC over MuJoCo's own rollouts: the real env is only stepped to act."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from mbplan import CEM, ICEM, MPC, MPPI
from mbplan.cli import main
from mbplan.models import MujocoSimulator
from mbplan.tasks import make_task


def simulator_mpc(env_id, planner_cls, seed=0, horizon=15, **planner_kwargs):
    task = make_task(env_id)
    env = task.make_env()
    sim = MujocoSimulator(env, nthread=2)
    planner = planner_cls.from_space(env.action_space, seed=seed, **planner_kwargs)
    mpc = MPC.for_model(
        sim,
        task.physics_cost,
        planner,
        horizon,
        terminated=task.physics_terminated if task.can_terminate else None,
    )
    return task, env, sim, mpc


@pytest.mark.parametrize("planner_cls", [CEM, MPPI], ids=["cem", "mppi"])
def test_a_replan_never_scores_worse_than_the_nominal(planner_cls):
    kwargs = dict(num_samples=16, iterations=1) if planner_cls is CEM else dict(num_samples=16)
    task, env, sim, mpc = simulator_mpc("HalfCheetah-v5", planner_cls, keep_nominal=True, **kwargs)
    env.reset(seed=0)
    mpc.reset()
    kept = 0
    for t in range(25):
        state = sim.get_state(env)
        nominal = mpc.plan  # the shifted previous plan, which the planner gets as warm start
        env.step(mpc.act(state))
        result = mpc.last_result
        if nominal is None:
            continue
        # re-score both from the same state, independently of the planner's bookkeeping
        costs = mpc.rollout(torch.from_numpy(state), torch.stack([result.actions, nominal]).double())
        assert costs[0] <= costs[1] + 1e-9, f"step {t}: new plan {costs[0]:.4f} > nominal {costs[1]:.4f}"
        assert result.cost == pytest.approx(float(costs[0]), rel=1e-5, abs=1e-5)
        kept += result.kept_nominal
    # 16 samples of one iteration lose to the nominal now and then; the rule mattered
    assert kept > 0


def test_without_keep_nominal_tiny_budgets_do_score_worse():
    task, env, sim, mpc = simulator_mpc("HalfCheetah-v5", MPPI, num_samples=16)
    env.reset(seed=0)
    mpc.reset()
    worse = 0
    for _ in range(25):
        state = sim.get_state(env)
        nominal = mpc.plan
        env.step(mpc.act(state))
        if nominal is not None:
            costs = mpc.rollout(
                torch.from_numpy(state), torch.stack([mpc.last_result.actions, nominal]).double()
            )
            worse += bool(costs[0] > costs[1])
    assert worse > 0  # so the test above checks something the planner alone does not ensure


def test_planning_never_steps_or_moves_the_real_env():
    task, env, sim, mpc = simulator_mpc("Hopper-v5", CEM, num_samples=32, iterations=2)
    env.reset(seed=1)
    mpc.reset()
    for _ in range(5):
        before = sim.get_state(env)
        qpos = env.unwrapped.data.qpos.copy()
        action = mpc.act(before)
        np.testing.assert_array_equal(sim.get_state(env), before)
        np.testing.assert_array_equal(env.unwrapped.data.qpos, qpos)
        env.step(action)
    assert sim.physics_steps == 5 * 2 * 32 * 15 * 4  # plans x iterations x N x H x frame skip


def test_simulator_mpc_keeps_the_inverted_pendulum_up_far_longer_than_chance():
    task = make_task("InvertedPendulum-v5")
    env = task.make_env()
    sim = MujocoSimulator(env, nthread=2)
    planner = ICEM.from_space(env.action_space, num_samples=64, iterations=2, seed=0)
    mpc = MPC.for_model(
        sim, task.physics_cost, planner, 15,
        terminal_cost=task.physics_cost_to_go, terminated=task.physics_terminated,
    )  # fmt: skip
    env.reset(seed=0)
    mpc.reset()
    steps = 0
    for _ in range(150):
        _, _, terminated, _, _ = env.step(mpc.act(sim.get_state(env)))
        steps += 1
        if terminated:
            break
    env.reset(seed=0)
    env.action_space.seed(0)
    chance = next(t for t in range(1, 1000) if env.step(env.action_space.sample())[2])
    assert steps == 150 and chance < 20, (steps, chance)


def test_simulator_mpc_runs_the_cheetah_forward():
    task, env, sim, mpc = simulator_mpc(
        "HalfCheetah-v5", CEM, num_samples=64, iterations=2, keep_nominal=True
    )
    env.reset(seed=0)
    mpc.reset()
    ret = sum(env.step(mpc.act(sim.get_state(env)))[1] for _ in range(60))
    rand_env = gym.make("HalfCheetah-v5")
    rand_env.reset(seed=0)
    rand_env.action_space.seed(0)
    rand = sum(rand_env.step(rand_env.action_space.sample())[1] for _ in range(60))
    assert ret > 60 and ret > rand + 50, (ret, rand)


def test_cli_plans_with_the_simulator(tmp_path):
    out = tmp_path / "run"
    main(["plan", "--env", "InvertedPendulum-v5", "--planner", "mppi", "--samples", "32",
          "--horizon", "10", "--temperature", "0.1", "--max-steps", "40", "--threads", "2",
          "--out", str(out), "--quiet"])  # fmt: skip
    config = json.loads((out / "config.json").read_text())
    summary = json.loads((out / "summary.json").read_text())
    assert config["model"] == "simulator" and config["threads"] == 2
    assert summary["episode_returns"] == [40.0]
    assert summary["physics_steps"] == 40 * 32 * 10 * 2 + 39 * 2 * 10 * 2  # + keep_nominal's pairs
    assert summary["physics_steps_per_s"] > 0


def test_cli_refuses_the_simulator_for_an_env_without_mujoco():
    with pytest.raises(SystemExit, match="needs a MuJoCo env"):
        main(["plan", "--env", "Pendulum-v1", "--model", "simulator", "--quiet"])
    with pytest.raises(SystemExit, match="no known dynamics"):
        main(["plan", "--env", "Hopper-v5", "--model", "true", "--quiet"])


def test_the_simulator_rolls_many_physics_states_at_once_as_it_rolls_each():
    """``SequenceRolloutCost`` over B physics states is one ``mujoco.rollout`` call of all
    B x N sequences, each starting the solver from its env's warm start: every state's
    costs are its unbatched costs bit for bit, and a batch of one is the unbatched call."""
    from mbplan import SequenceRolloutCost
    from mbplan.mpc import BatchMPC

    task = make_task("Hopper-v5")
    envs = [task.make_env() for _ in range(3)]
    sim = MujocoSimulator(envs[0], nthread=2)
    for i, env in enumerate(envs):  # three states mid-motion, with contacts
        env.reset(seed=i)
        for _ in range(20 + 5 * i):
            env.step(env.action_space.sample() * 0 + 0.3 * (-1) ** i)
    states = torch.as_tensor(np.stack([sim.get_state(e) for e in envs]))
    g = torch.Generator().manual_seed(0)
    actions = torch.rand(3, 16, 10, envs[0].action_space.shape[0], generator=g) * 2 - 1
    rollout = SequenceRolloutCost(sim, task.physics_cost, terminated=task.physics_terminated)
    batched = rollout(states, actions)
    assert batched.shape == (3, 16)
    for b in range(3):
        assert torch.equal(batched[b], rollout(states[b], actions[b]))
    assert torch.equal(rollout(states[:1], actions[:1])[0], rollout(states[0], actions[0]))
    with pytest.raises(ValueError, match=r"states \(B, nx\)"):
        rollout(states[0], actions)
    planner = CEM.from_space(envs[0].action_space, num_samples=16, iterations=2, seed=1, keep_nominal=True)
    acts = BatchMPC(rollout, planner, horizon=10).act(states.numpy())
    assert acts.shape == (3, envs[0].action_space.shape[0])

    # the physics states are planned from in float64, as MPC plans: a batch of one is MPC
    def make():
        return CEM.from_space(envs[0].action_space, num_samples=16, iterations=2, seed=1)

    batch, single = BatchMPC(rollout, make(), horizon=10), MPC(rollout, make(), horizon=10)
    assert np.array_equal(batch.act(states[1:2].numpy())[0], single.act(states[1].numpy()))
    assert batch.last_result.states[0].cost == single.last_result.cost
    sim.close()
