import numpy as np
import pytest
import torch

import mbplan
from mbplan import CEM, MPC, MPPI, RandomShooting, Rollout, RolloutCost, rollout_states


def integrator(x, u):
    return x + u


def distance_cost(x, u, nxt):
    return (nxt**2).sum(dim=1)


def test_rollout_cost_sums_steps_terminal_and_honours_termination():
    actions = torch.tensor([[[1.0], [1.0], [1.0]], [[-1.0], [0.0], [0.0]]])  # (2, 3, 1)
    state = torch.tensor([0.0])
    rc = RolloutCost(integrator, distance_cost)
    # x: 1, 2, 3 -> 1 + 4 + 9; x: -1, -1, -1 -> 3.
    assert torch.allclose(rc(state, actions), torch.tensor([14.0, 3.0]))
    rc = RolloutCost(integrator, distance_cost, terminal_cost=lambda x: 10 * x[:, 0])
    assert torch.allclose(rc(state, actions), torch.tensor([44.0, -7.0]))
    # Terminated once x >= 2: the cost of the step that terminates counts, later ones and
    # the terminal cost do not.
    rc = RolloutCost(
        integrator, distance_cost, terminal_cost=lambda x: 10 * x[:, 0], terminated=lambda x: x[:, 0] >= 2
    )
    assert torch.allclose(rc(state, actions), torch.tensor([5.0, -7.0]))
    states = rollout_states(integrator, state, actions)
    assert states.shape == (2, 4, 1)
    assert torch.equal(states[0, :, 0], torch.tensor([0.0, 1.0, 2.0, 3.0]))


def test_act_returns_first_action_and_shifts_the_plan():
    planner = CEM([-1.0], [1.0], num_samples=100, iterations=3, seed=0)
    mpc = MPC.for_model(integrator, distance_cost, planner, horizon=5)
    a = mpc.act(np.array([3.0], dtype=np.float32))
    assert isinstance(a, np.ndarray) and a.shape == (1,)
    first_plan = mpc.last_result.actions
    assert a[0] == pytest.approx(first_plan[0, 0].item())
    assert a[0] < -0.8  # heads for 0 at full speed
    assert torch.equal(mpc.plan[:-1], first_plan[1:])
    assert torch.equal(mpc.plan[-1], first_plan[-1])  # tail padded with the last action
    t = mpc.act(torch.tensor([2.0]))
    assert isinstance(t, torch.Tensor)
    assert len(mpc.plan_ms) == 2


def test_warm_start_is_the_shifted_plan():
    seen = []

    class Spy(RandomShooting):
        def plan(self, objective, warm_start=None, **kw):
            seen.append(None if warm_start is None else warm_start.clone())
            return super().plan(objective, warm_start, **kw)

    mpc = MPC.for_model(integrator, distance_cost, Spy([-1.0], [1.0], 50, seed=0), horizon=4, pad="center")
    mpc.act(np.array([2.0]))
    plan0 = mpc.last_result.actions
    mpc.act(np.array([1.0]))
    assert seen[0] is None
    assert torch.equal(seen[1], torch.cat([plan0[1:], torch.zeros(1, 1)]))
    mpc.reset()
    mpc.act(np.array([1.0]))
    assert seen[2] is None


def test_replan_every_and_open_loop():
    calls = []
    planner = MPPI([-1.0], [1.0], num_samples=64, seed=0)
    original = planner.plan
    planner.plan = lambda *a, **k: calls.append(1) or original(*a, **k)
    mpc = MPC.for_model(integrator, distance_cost, planner, horizon=6, replan_every=3)
    for _ in range(7):
        mpc.act(np.array([1.0]))
    assert len(calls) == 3  # steps 0, 3, 6
    calls.clear()
    mpc = MPC.for_model(integrator, distance_cost, planner, horizon=3, open_loop=True)
    actions = [mpc.act(np.array([1.0]))[0] for _ in range(5)]
    assert len(calls) == 1
    plan = mpc.last_result.actions[:, 0].numpy()
    np.testing.assert_allclose(actions[:3], plan)
    assert actions[3] == actions[4] == pytest.approx(plan[-1])


def test_bad_arguments_are_named():
    p = CEM([-1.0], [1.0])
    with pytest.raises(ValueError, match="horizon"):
        MPC.for_model(integrator, distance_cost, p, horizon=0)
    with pytest.raises(ValueError, match="replan_every"):
        MPC.for_model(integrator, distance_cost, p, horizon=3, replan_every=0)
    with pytest.raises(ValueError, match="state holds NaN"):
        MPC.for_model(integrator, distance_cost, p, horizon=3).act(np.array([np.nan]))


def test_compiled_rollout_matches_eager():
    task = mbplan.make_task("Pendulum-v1")
    actions = torch.rand(64, 10, 1, generator=torch.Generator().manual_seed(0)) * 4 - 2
    state = torch.tensor([-1.0, 0.0, 0.5])
    eager = RolloutCost(task.dynamics, task.cost)(state, actions)
    compiled = RolloutCost(task.dynamics, task.cost, compile=True)(state, actions)
    assert torch.allclose(eager, compiled, rtol=1e-4, atol=1e-4)


def test_mpc_takes_a_rollout_and_for_model_picks_the_one_a_model_calls_for():
    from mbplan.models import DynamicsModel, MLPModel
    from mbplan.mpc import rollout_for
    from mbplan.rollout import Rollout, TrajectorySampler

    planner = CEM([-1.0], [1.0], num_samples=50, iterations=2, seed=0)
    rollout = RolloutCost(integrator, distance_cost)
    mpc = MPC(rollout, planner, horizon=4)
    assert mpc.rollout is rollout
    a = mpc.act(np.array([2.0], dtype=np.float32))
    assert float(a[0]) < 0  # towards the origin
    with pytest.raises(TypeError, match=r"MPC takes a Rollout .* MPC\.for_model"):
        MPC(integrator, planner, horizon=4)
    assert isinstance(rollout_for(integrator, distance_cost, compile=False), RolloutCost)
    learned = DynamicsModel(MLPModel(2, 1, hidden=8, depth=1, seed=0), 1, 1)  # a learned model
    sampler = rollout_for(learned, distance_cost, num_particles=4, seed=1)
    assert isinstance(sampler, TrajectorySampler) and sampler.num_particles == 4
    with pytest.raises(TypeError, match="num_particles"):  # each rollout owns its options
        MPC.for_model(integrator, distance_cost, planner, 4, num_particles=5)

    class Discounted(Rollout):
        """A new way of scoring is a subclass; MPC does not change."""

        def __call__(self, state, actions):
            x, total = state.reshape(1, -1).expand(actions.shape[0], -1), 0.0
            for t in range(actions.shape[1]):
                x = integrator(x, actions[:, t])
                total = total + 0.5**t * distance_cost(x, actions[:, t], x)
            return total

    assert MPC(Discounted(), planner, horizon=3).act(np.array([1.0]))[0] < 0


def test_mpc_defaults_replan_every_step_and_time_each_plan():
    import time as _time

    calls = []

    class Slow(CEM):
        def plan(self, objective, warm_start=None, **kw):
            calls.append(1)
            _time.sleep(0.02)
            return super().plan(objective, warm_start, **kw)

    mpc = MPC(RolloutCost(integrator, distance_cost), Slow([-1.0], [1.0], num_samples=20, iterations=1), 3)
    for _ in range(3):
        mpc.act(np.array([1.0]))
    assert len(calls) == 3  # closed loop by default: a plan per step
    assert len(mpc.plan_ms) == 3 and all(20.0 <= ms < 500.0 for ms in mpc.plan_ms)  # milliseconds


def test_mpc_flattens_a_multi_dimensional_state():
    # a double integrator (x, v): the measured state may come as (2,) or (1, 2)
    def dynamics(x, u):
        return torch.stack([x[:, 0] + 0.1 * x[:, 1], x[:, 1] + 0.1 * u[:, 0]], dim=1)

    def cost(x, u, nxt):
        return nxt[:, 0] ** 2 + 0.1 * nxt[:, 1] ** 2

    planner = CEM([-1.0], [1.0], num_samples=60, iterations=3, seed=0)
    mpc = MPC(RolloutCost(dynamics, cost), planner, horizon=10)
    a = mpc.act(np.array([[1.0, 0.0]], dtype=np.float32))
    assert a.shape == (1,) and float(a[0]) < 0  # brake towards the origin
    assert mpc.act(torch.tensor([1.0, 0.0])).shape == (1,)


def test_mpc_edges_the_mutation_run_of_mpc_py_found_untested():
    # each assertion below fails on a mutant of mpc.py that the earlier tests let live
    class Spy(CEM):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.plans, self.advanced = 0, []

        def plan(self, objective, warm_start=None, **kw):
            self.plans += 1
            return super().plan(objective, warm_start, **kw)

        def advance(self, steps=1):
            self.advanced.append(steps)
            super().advance(steps)

    rollout = RolloutCost(integrator, distance_cost)
    one = MPC(rollout, Spy([-1.0], [1.0], num_samples=10, iterations=1), horizon=1)  # H = 1 is allowed
    assert one.act(np.array([0.5])).shape == (1,)
    spy = Spy([-1.0], [1.0], num_samples=10, iterations=1)
    every2 = MPC(rollout, spy, horizon=4, replan_every=2)
    for _ in range(5):
        every2.act(np.array([1.0]))
    assert spy.plans == 3 and spy.advanced == [1] * 5  # steps 0, 2, 4; the planner told of each step
    # the tail padded with the bounds' centre, one row of nu = 2 actions
    two = CEM([-1.0, 0.0], [1.0, 4.0], num_samples=20, iterations=1, seed=0)
    mpc = MPC(RolloutCost(lambda x, u: x + u, lambda x, u, n: (n**2).sum(1)), two, horizon=3, pad="center")
    mpc.act(np.zeros(2, dtype=np.float32))
    assert mpc.plan.shape == (3, 2) and torch.equal(mpc.plan[-1], torch.tensor([0.0, 2.0]))

    class Float64(Rollout):
        state_dtype = torch.float64

        def __call__(self, state, actions):
            seen.append(state.dtype)
            return (actions**2).sum(dim=(1, 2))

    seen = []
    MPC(Float64(), CEM([-1.0], [1.0], num_samples=10, iterations=1), horizon=2).act(np.array([1.0]))
    assert seen and all(d == torch.float64 for d in seen)  # measured in the rollout's dtype


def test_a_state_or_cost_of_the_wrong_shape_is_named_not_planned_on():
    task = mbplan.make_task("Pendulum-v1")
    planner = CEM([-2.0], [2.0], num_samples=20, iterations=1)
    mpc = MPC.for_model(task.dynamics, task.cost, planner, 5)
    # a measured state of 5 numbers for a 3-number model: Pendulum's equations would
    # read its first three columns and plan on, silently
    with pytest.raises(ValueError, match=r"took states \(2, 5\) .* returned \(2, 3\)"):
        mpc.act(np.zeros(5))
    assert np.isfinite(mpc.act(np.array([1.0, 0.0, 0.0]))).all()  # the right size still plans
    # a cost of shape (B, 1) would broadcast the total into (N, N)
    column = MPC.for_model(task.dynamics, lambda x, u, nxt: (x**2).sum(1, keepdim=True), planner, 5)
    with pytest.raises(ValueError, match=r"step cost returned \(2, 1\)"):
        column.act(np.array([1.0, 0.0, 0.0]))
    # a cost summed over the batch (a scalar) or of one entry: smaller than a batch, named too
    for shrunk, got in ((lambda x, u, nxt: (x**2).sum(), "\\(\\)"), (lambda x, u, nxt: x[:1, 0], "\\(1,\\)")):
        with pytest.raises(ValueError, match=f"step cost returned {got}"):
            RolloutCost(task.dynamics, shrunk)(torch.tensor([1.0, 0.0, 0.0]), torch.zeros(4, 3, 1))
    for kw, name in (
        (dict(terminal_cost=lambda x: x), "terminal cost returned \\(2, 3\\)"),
        (dict(terminated=lambda x: x[:, :1] > 0), "termination returned \\(2, 1\\)"),
        (dict(terminal_cost=lambda x: x[:1, 0]), "terminal cost returned \\(1,\\)"),
        (dict(terminated=lambda x: (x[:, 0] > 0).all()), "termination returned \\(\\)"),
    ):
        rollout = RolloutCost(task.dynamics, task.cost, **kw)
        with pytest.raises(ValueError, match=name):
            rollout(torch.tensor([1.0, 0.0, 0.0]), torch.zeros(4, 3, 1))


def test_the_0_1_form_mpc_model_cost_planner_horizon_warns_and_acts_as_for_model():
    """Code written against mbplan 0.1's ``MPC(dynamics, cost, planner, horizon=H)`` still
    runs, with a DeprecationWarning naming ``MPC.for_model``, and plans as ``for_model`` does."""

    def planner():
        return MPPI(-np.ones(1), np.ones(1), num_samples=64, noise_std=0.5, temperature=1.0, seed=3)

    new = MPC.for_model(integrator, distance_cost, planner(), horizon=5)
    with pytest.warns(DeprecationWarning, match=r"MPC\.for_model"):
        old = MPC(integrator, distance_cost, planner(), horizon=5)
    with pytest.warns(DeprecationWarning):
        positional = MPC(integrator, distance_cost, planner(), 5, terminal_cost=lambda x: x[:, 0] ** 2)
    assert isinstance(positional.rollout, RolloutCost) and positional.rollout.terminal_cost is not None
    state = np.array([2.0])
    assert np.array_equal(new.act(state), old.act(state))
    # as in 0.1, a learned model's options are ignored for known dynamics
    with pytest.warns(DeprecationWarning):
        quiet = MPC(integrator, distance_cost, planner(), horizon=5, num_particles=3, risk=1.0)
    assert np.array_equal(quiet.act(state), MPC.for_model(integrator, distance_cost, planner(), 5).act(state))
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="replan_every"):
        MPC(integrator, distance_cost, planner(), horizon=5, replan_every=0)
    with pytest.raises(TypeError, match="takes a Rollout"):
        MPC(integrator, planner(), 5)
