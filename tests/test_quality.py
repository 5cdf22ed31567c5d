"""Closed-loop solution quality with the true model, on the real envs.

Thresholds are ones a broken planner or MPC loop cannot pass: a planner that returned
random actions scores about -1200 on Pendulum, never leaves the wall's shadow on
PointObstacle with a short horizon, and never raises the cart-pole.
"""

import numpy as np
import pytest

import mbplan
from mbplan import CEM, MPC, MPPI, RandomShooting


def episode(env_id, make_planner, horizon, seed, *, open_loop=False, terminal=False, **env_kwargs):
    """Run one MPC episode; return (step costs, infos, final obs)."""
    task = mbplan.make_task(env_id, **env_kwargs)
    env = task.make_env()
    planner = make_planner(env.action_space, seed)
    mpc = MPC.for_model(
        task.dynamics,
        task.cost,
        planner,
        horizon,
        open_loop=open_loop,
        terminal_cost=task.cost_to_go if terminal else None,
    )
    obs, _ = env.reset(seed=seed)
    costs, infos, done = [], [], False
    while not done:
        obs, reward, terminated, truncated, info = env.step(mpc.act(obs))
        costs.append(-reward)
        infos.append(info)
        done = terminated or truncated
    return np.array(costs), infos, obs


@pytest.mark.parametrize(
    "make_planner",
    [
        pytest.param(lambda s, seed: CEM(s.low, s.high, 300, iterations=5, seed=seed), id="cem"),
        pytest.param(
            lambda s, seed: MPPI(s.low, s.high, 1000, noise_std=1.0, temperature=1.0, seed=seed), id="mppi"
        ),
    ],
)
def test_pendulum_swing_up_from_gymnasium_resets(make_planner):
    returns = [-episode("Pendulum-v1", make_planner, 30, seed)[0].sum() for seed in range(3)]
    assert len(returns) == 3
    assert np.mean(returns) > -200, returns


def _reaches_goal_cleanly(make_planner, horizon=30, terminal=False, seeds=range(3)):
    out = []
    for seed in seeds:
        costs, infos, _ = episode("mbplan/PointObstacle-v0", make_planner, horizon, seed, terminal=terminal)
        out.append((costs.sum(), any(i["collision"] for i in infos), infos[-1]["goal_distance"]))
    return out


def cem_point(s, seed):
    return CEM(s.low, s.high, 200, iterations=5, init_std=1.0, seed=seed)


@pytest.mark.parametrize(
    "make_planner",
    [
        pytest.param(cem_point, id="cem"),
        pytest.param(
            lambda s, seed: MPPI(s.low, s.high, 1000, noise_std=0.5, temperature=0.3, seed=seed), id="mppi"
        ),
    ],
)
def test_point_obstacle_goal_reached_without_touching_the_wall(make_planner):
    for total, collided, final_distance in _reaches_goal_cleanly(make_planner):
        assert not collided
        assert final_distance < 0.1
        assert total < 45


def test_random_shooting_does_worse_with_the_same_budget():
    seeds = range(4)
    cem = [c for c, _, _ in _reaches_goal_cleanly(cem_point, seeds=seeds)]
    rs = [
        c
        for c, _, _ in _reaches_goal_cleanly(
            lambda s, seed: RandomShooting(s.low, s.high, 1000, seed=seed), seeds=seeds
        )
    ]
    assert np.mean(rs) > 1.1 * np.mean(cem), (rs, cem)


def test_terminal_cost_lets_the_horizon_shrink():
    # H = 8 sees 0.8 m ahead: without V(x_H) the point presses against the wall; with
    # the task's cost-to-go heuristic it goes around and arrives.
    myopic = _reaches_goal_cleanly(cem_point, horizon=8, seeds=[0])
    helped = _reaches_goal_cleanly(cem_point, horizon=8, terminal=True, seeds=[0])
    assert myopic[0][2] > 1.0
    assert helped[0][2] < 0.1 and not helped[0][1]


def test_mpc_beats_open_loop_under_pushes():
    def planner(s, seed):
        return CEM(s.low, s.high, 300, iterations=5, seed=seed)

    def final_errors(open_loop, push):
        errs, totals = [], []
        for seed in range(5):
            costs, _, obs = episode("mbplan/Cart1D-v0", planner, 50, seed, open_loop=open_loop, push=push)
            errs.append(abs(obs[0] - 1.0))
            totals.append(costs.sum())
        return np.mean(errs), np.mean(totals)

    mpc_err, mpc_cost = final_errors(False, 1.0)
    ol_err, ol_cost = final_errors(True, 1.0)
    assert mpc_err < 0.5 * ol_err
    assert mpc_cost < 0.8 * ol_cost
    # Without pushes the two agree closely: the gap is the disturbance, not the planner.
    calm_mpc, _ = final_errors(False, 0.0)
    assert calm_mpc < 0.05


def test_cem_swings_the_cartpole_up_and_holds_it():
    costs, _, obs = episode(
        "mbplan/CartPoleSwingUp-v0", lambda s, seed: CEM(s.low, s.high, 500, iterations=5, seed=seed), 25, 0
    )
    assert len(costs) == 40
    assert costs[-10:].mean() < 0.1, costs[-10:]
    assert abs(abs(obs[2]) - np.pi) < 0.3
