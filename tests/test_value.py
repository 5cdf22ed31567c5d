"""Value-guided MPC's pieces: discounting, proposals, a critic as the terminal cost, a policy's plans."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

import mbplan.tasks  # noqa: F401 - registers mbplan's envs
from mbplan.agents.sac.networks import SquashedGaussianActor, TwinQ
from mbplan.buffer import ReplayBuffer
from mbplan.models import DynamicsModel, ProbabilisticEnsemble
from mbplan.models.simulator import MujocoSimulator
from mbplan.mpc import MPC
from mbplan.planners import make_planner
from mbplan.rollout import RolloutCost, SequenceRolloutCost, TrajectorySampler
from mbplan.tasks import make_task
from mbplan.value import CriticValue, TDValue, policy_proposals, simulator_step

G = 0.9


def _cart():
    task = make_task("mbplan/Cart1D-v0")
    actions = torch.rand(5, 4, 1, generator=torch.Generator().manual_seed(1)) * 2 - 1
    return task, torch.tensor([0.3, -0.2]), actions


def _by_hand(task, state, actions, terminal) -> torch.Tensor:
    """sum_t G^t c_t + G^H V(x_H), one sequence at a time, in a plain loop."""
    out = []
    for seq in actions:
        x, total = state.reshape(1, -1), 0.0
        for t, u in enumerate(seq):
            nxt = task.dynamics(x, u.reshape(1, -1))
            total += G**t * float(task.cost(x, u.reshape(1, -1), nxt)[0])
            x = nxt
        out.append(total + G ** len(seq) * float(terminal(x)[0]))
    return torch.tensor(out)


def terminal(x: torch.Tensor) -> torch.Tensor:
    return 3.0 * x[:, 0] ** 2 + x[:, 1]


class _Sequences:
    """A whole-sequence model made of the cart's equations (SequenceRolloutCost's interface)."""

    def __init__(self, task) -> None:
        self.task = task

    def rollout_sequences(self, state, actions):
        x = state.reshape(1, -1).to(torch.float64).expand(actions.shape[0], -1)
        out = []
        for t in range(actions.shape[1]):
            x = self.task.dynamics(x, actions[:, t].to(torch.float64))
            out.append(x)
        return torch.stack(out, dim=1)


def test_every_rollout_discounts_its_steps_and_its_terminal_cost() -> None:
    task, state, actions = _cart()
    want = _by_hand(task, state, actions, terminal)
    known = RolloutCost(task.dynamics, task.cost, terminal_cost=terminal, discount=G)
    seq = SequenceRolloutCost(_Sequences(task), task.cost, terminal_cost=terminal, discount=G)
    torch.testing.assert_close(known(state, actions), want.to(torch.float32), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(seq(state, actions), want.to(torch.float32), rtol=1e-5, atol=1e-5)
    # trajectory sampling with the deterministic "mean" propagation is the rollout of the model's mean
    ens = ProbabilisticEnsemble(3, 2, 2, 8, 1, seed=0)
    model = DynamicsModel(ens, 2, 1)
    ts = TrajectorySampler(model, task.cost, propagation="mean", terminal_cost=terminal, discount=G)
    through_mean = RolloutCost(model, task.cost, terminal_cost=terminal, discount=G)
    torch.testing.assert_close(ts(state, actions), through_mean(state, actions), rtol=1e-5, atol=1e-5)
    undiscounted = RolloutCost(task.dynamics, task.cost, terminal_cost=terminal)
    assert not torch.allclose(undiscounted(state, actions), known(state, actions))
    for bad in (0.0, 1.5, -0.1):
        with pytest.raises(ValueError, match="discount"):
            RolloutCost(task.dynamics, task.cost, discount=bad)


TARGET = torch.tensor([[0.7], [-0.4], [0.9], [0.1]])  # (H, nu)


def objective(actions: torch.Tensor) -> torch.Tensor:
    return ((actions - TARGET) ** 2).sum(dim=(1, 2))


@pytest.mark.parametrize("name", ["random", "cem", "icem", "mppi"])
def test_a_proposal_better_than_every_sample_wins(name: str) -> None:
    from gymnasium.spaces import Box

    space = Box(-5.0, 5.0, shape=(1,))
    settings = dict(samples=8, iterations=2, noise_std=3.0, temperature=1e-3, seed=0)
    plain = make_planner(name, space, **settings).plan(objective, horizon=4)
    assert plain.cost > 0.5 and plain.proposal_share is None  # the samples alone miss by far
    decoys = torch.full((3, 4, 1), 4.0)
    proposals = torch.cat([decoys, TARGET.unsqueeze(0), torch.full((1, 4, 1), 9.0)])  # the last is clipped
    result = make_planner(name, space, **settings).plan(objective, horizon=4, proposals=proposals)
    assert result.cost == pytest.approx(0.0, abs=1e-6)
    # random shooting and iCEM return the best sequence; CEM and MPPI their refitted mean
    torch.testing.assert_close(result.actions, TARGET, atol=1e-3 if name != "cem" else 0.05, rtol=0)
    assert result.proposal_share is not None and result.proposal_share > 0.0
    if name in ("random", "mppi"):
        assert result.proposal_share == pytest.approx(1.0)


def test_bad_proposals_are_refused_by_name() -> None:
    from gymnasium.spaces import Box

    planner = make_planner("cem", Box(-1.0, 1.0, shape=(1,)), samples=8)
    with pytest.raises(ValueError, match=r"proposals must have shape \(M >= 1, H=4, nu=1\)"):
        planner.plan(objective, horizon=4, proposals=torch.zeros(2, 3, 1))
    with pytest.raises(ValueError, match="NaN"):
        planner.plan(objective, horizon=4, proposals=torch.full((1, 4, 1), float("nan")))
    assert planner._proposals is None  # nothing left over for the next plan


def test_mpc_hands_its_proposals_to_every_plan_and_reports_their_share() -> None:
    task = make_task("mbplan/Cart1D-v0")
    env = task.make_env()
    planner = make_planner("mppi", env.action_space, samples=16, temperature=0.01, seed=0)
    seen = []

    def propose(state: torch.Tensor, horizon: int) -> torch.Tensor:
        seen.append(state.clone())
        return torch.zeros(2, horizon, 1)

    mpc = MPC(RolloutCost(task.dynamics, task.cost), planner, 6, proposals=propose)
    x = np.array([0.2, 0.0], dtype=np.float32)
    for _ in range(3):
        mpc.act(x)
    assert len(seen) == 3 and torch.equal(seen[0], torch.tensor([0.2, 0.0]))
    share = mpc.trace()["plan_proposal_share"]
    assert share.shape == (3,) and np.all((share >= 0) & (share <= 1))


class _CostToGoCritic(nn.Module):
    """Q(o, a) = -V(o) of the point mass's own cost-to-go, twice: a critic that knows the way."""

    def __init__(self, task, learned: nn.Module | None = None) -> None:
        super().__init__()
        self.task, self.learned = task, learned
        self.dummy = nn.Parameter(torch.zeros(()))

    def forward(self, obs, act):
        v = self.learned(obs).squeeze(-1) if self.learned is not None else -self.task.cost_to_go(obs)
        return v, v


class _ZeroActor(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.dummy = nn.Parameter(torch.zeros(()))

    def forward(self, obs, deterministic=False, generator=None):
        return obs.new_zeros(obs.shape[0], 2), obs.new_zeros(obs.shape[0])


def _fitted_value(task) -> nn.Module:
    """A small network regressed on the cost-to-go over the arena: a learned value."""
    g = torch.Generator().manual_seed(0)
    lo, hi = torch.tensor([-1.6, -1.1, -1.0, -1.0]), torch.tensor([1.6, 1.1, 1.0, 1.0])
    x = lo + (hi - lo) * torch.rand(20_000, 4, generator=g)
    y = -task.cost_to_go(x).unsqueeze(1)
    scale = float(y.abs().max())
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(4, 128), nn.Tanh(), nn.Linear(128, 128), nn.Tanh(), nn.Linear(128, 1))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for i in range(2500):
        idx = torch.randint(0, x.shape[0], (512,), generator=g)
        loss = ((net(x[idx]) - y[idx] / scale) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i == 1500:
            for group in opt.param_groups:
                group["lr"] = 1e-3

    class Scaled(nn.Module):
        def forward(self, o):
            return net(o) * scale

    return Scaled()


def _reaches_goal(task, terminal_cost, steps: int = 60) -> tuple[bool, float]:
    env = task.make_env()
    planner = make_planner("cem", env.action_space, samples=300, iterations=4, seed=0)
    mpc = MPC(RolloutCost(task.dynamics, task.cost, terminal_cost=terminal_cost), planner, 5)
    obs, _ = env.reset(seed=0)
    for _ in range(steps):
        obs, *_ = env.step(mpc.act(obs))
    dist = float(np.hypot(obs[0] - task.GOAL[0], obs[1] - task.GOAL[1]))
    return dist < 0.2, dist


def test_the_terminal_value_gets_a_short_horizon_round_the_wall() -> None:
    task = make_task("mbplan/PointObstacle-v0")
    greedy, d_greedy = _reaches_goal(task, None)
    assert not greedy, (
        f"with H = 5 and no value the point should stall at the wall (ended {d_greedy:.2f} away)"
    )
    known = CriticValue(_CostToGoCritic(task), _ZeroActor())
    assert _reaches_goal(task, known)[0]
    learned = CriticValue(_CostToGoCritic(task, _fitted_value(task)), _ZeroActor())
    ok, dist = _reaches_goal(task, learned)
    assert ok, f"the fitted value should lead round the wall too (ended {dist:.2f} from the goal)"


def test_critic_value_is_the_pessimistic_twin() -> None:
    torch.manual_seed(0)
    critic, actor = (
        TwinQ(3, 1, [16], torch.Generator().manual_seed(0)),
        SquashedGaussianActor(3, 1, [16], torch.Generator().manual_seed(1)),
    )
    x = torch.randn(7, 3, dtype=torch.float64)
    a, _ = actor(x.float(), deterministic=True)
    q1, q2 = critic(x.float(), a)
    v = CriticValue(critic, actor)
    torch.testing.assert_close(v.value(x), torch.minimum(q1, q2).double())
    torch.testing.assert_close(v(x), -torch.minimum(q1, q2).double())
    torch.testing.assert_close(CriticValue(critic, actor, pessimism=0.0).value(x), ((q1 + q2) / 2).double())
    assert v.value(x).dtype == torch.float64
    # the optimistic view of the twins at c = 1 is their maximum; the value itself is unchanged
    torch.testing.assert_close(v.optimistic(1.0).value(x), torch.maximum(q1, q2).double())
    torch.testing.assert_close(v.value(x), torch.minimum(q1, q2).double())


def test_policy_proposals_roll_the_policy_through_the_model() -> None:
    task = make_task("mbplan/Cart1D-v0")
    actor = SquashedGaussianActor(2, 1, [16], torch.Generator().manual_seed(0))
    propose = policy_proposals(actor, task.dynamics, num=4, low=[-1.0], high=[1.0])
    state = torch.tensor([0.1, 0.0])
    seqs = propose(state, 6)
    assert seqs.shape == (4, 6, 1) and seqs.abs().max() <= 1.0
    x = state.reshape(1, -1)
    for t in range(6):  # the first sequence is the policy's mean action, step by step
        a, _ = actor(x, deterministic=True)
        torch.testing.assert_close(seqs[0, t], a[0], atol=1e-6, rtol=0)
        x = task.dynamics(x, a)
    assert not torch.allclose(seqs[1], seqs[2])  # the others sample the policy
    wide = policy_proposals(actor, task.dynamics, num=1, low=[-4.0], high=[2.0])(state, 1)
    a0, _ = actor(state.reshape(1, -1), deterministic=True)
    torch.testing.assert_close(wide[0, 0], -4.0 + (a0[0] + 1) * 3.0, atol=1e-6, rtol=0)


@pytest.mark.parametrize("env_id", ["Hopper-v5", "HalfCheetah-v5", "InvertedPendulum-v5"])
def test_observation_of_a_physics_state_is_the_envs_and_the_simulator_steps_as_the_env(env_id: str) -> None:
    task = make_task(env_id)
    env = task.make_env()
    sim = MujocoSimulator(env, nthread=1)
    obs, _ = env.reset(seed=3)
    for _ in range(4):
        obs, *_ = env.step(env.action_space.sample())
    state = torch.as_tensor(sim.get_state(env)).unsqueeze(0)
    np.testing.assert_allclose(task.observation(state)[0].numpy(), obs, atol=1e-6)
    u = torch.as_tensor(env.action_space.sample(), dtype=torch.float64).unsqueeze(0)
    nxt = simulator_step(sim)(state.repeat(2, 1), u.repeat(2, 1))
    env_obs, *_ = env.step(u[0].numpy())
    np.testing.assert_allclose(task.observation(nxt)[1].numpy(), env_obs, atol=1e-6)


def test_the_value_and_the_proposals_refuse_bad_settings_and_handle_one_row_and_many_actions() -> None:
    critic = TwinQ(4, 2, [8], torch.Generator().manual_seed(0))
    actor = SquashedGaussianActor(4, 2, [8], torch.Generator().manual_seed(1))
    with pytest.raises(ValueError, match="pessimism"):
        CriticValue(critic, actor, pessimism=-0.5)
    x = torch.randn(1, 4)  # one row: the twins' minimum still, not their mean
    a, _ = actor(x, deterministic=True)
    q1, q2 = critic(x, a)
    torch.testing.assert_close(CriticValue(critic, actor).value(x), torch.minimum(q1, q2))
    task = make_task("mbplan/PointObstacle-v0")
    with pytest.raises(ValueError, match="num"):
        policy_proposals(actor, task.dynamics, num=0, low=[-1.0, -1.0], high=[1.0, 1.0])
    # two action dimensions with their own bounds
    seqs = policy_proposals(actor, task.dynamics, num=2, low=[-2.0, 0.0], high=[2.0, 1.0])(torch.zeros(4), 3)
    a0, _ = actor(torch.zeros(1, 4), deterministic=True)
    torch.testing.assert_close(
        seqs[0, 0], torch.stack([2.0 * a0[0, 0], (a0[0, 1] + 1) / 2]), atol=1e-6, rtol=0
    )


def test_policy_proposals_draw_from_the_generator_they_are_given() -> None:
    task = make_task("mbplan/Cart1D-v0")
    actor = SquashedGaussianActor(2, 1, [16], torch.Generator().manual_seed(0))
    state = torch.tensor([0.1, 0.0])

    def draw(gen):
        return policy_proposals(actor, task.dynamics, num=3, low=[-1.0], high=[1.0], generator=gen)(state, 4)

    torch.manual_seed(123)
    same_a, same_b = draw(torch.Generator().manual_seed(5)), draw(torch.Generator().manual_seed(5))
    torch.testing.assert_close(same_a, same_b)
    assert not torch.allclose(same_a[1:], draw(torch.Generator().manual_seed(6))[1:])
    torch.manual_seed(1)
    unseeded_a = draw(None)
    torch.manual_seed(2)  # without a generator: a fixed seed of its own, not the global RNG
    torch.testing.assert_close(unseeded_a, draw(None))


# ---------------------------------------------------------------- the TD value, fitted on the data


def _n_step_by_hand(buf: ReplayBuffer, p: int, n: int, gamma: float):
    """The n-step sum from position p in a plain loop over the stored transitions."""
    data = buf.get()
    total, k = 0.0, 0
    while True:
        total += gamma**k * float(data.reward[p + k])
        k += 1
        last = p + k - 1
        if data.terminated[last]:
            return total, data.next_obs[last], 0.0
        if data.truncated[last] or k == n or p + k == len(buf):
            return total, data.next_obs[last], gamma**k


@pytest.mark.parametrize("capacity", [100, 13], ids=["filling", "wrapped"])
def test_n_step_returns_stop_at_an_episode_end_at_n_and_at_the_newest(capacity: int) -> None:
    buf = ReplayBuffer(1, 1, capacity=capacity, seed=0)
    rng = np.random.default_rng(0)
    # episodes of lengths 4 (terminated), 3 (truncated), 5 (terminated), then 6 still running
    t = 0
    for length, how in ((4, "term"), (3, "trunc"), (5, "term"), (6, "running")):
        for i in range(length):
            end = i == length - 1
            buf.add([t], [0.0], [t + 1], float(rng.normal()), how == "term" and end, how == "trunc" and end)
            t += 1
    positions = np.arange(len(buf))
    for n in (1, 3, 7):
        obs, reward, nxt, discount = buf.n_step(positions, n, 0.9)
        data = buf.get()
        np.testing.assert_array_equal(obs, data.obs)
        for p in positions:
            want_r, want_next, want_d = _n_step_by_hand(buf, int(p), n, 0.9)
            assert reward[p] == pytest.approx(want_r, rel=1e-6, abs=1e-6)
            np.testing.assert_array_equal(nxt[p], want_next)
            assert discount[p] == pytest.approx(want_d, rel=1e-6)
    assert reward.dtype == np.float32 and discount.dtype == np.float32
    with pytest.raises(IndexError, match="positions"):
        buf.n_step(np.array([len(buf)]), 2, 0.9)
    with pytest.raises(ValueError, match="n must be"):
        buf.n_step(positions, 0, 0.9)


def _chain(length: int, episodes: int) -> ReplayBuffer:
    """A deterministic walk along ``length`` one-hot states, reward 1 a step, terminated at the end."""
    buf = ReplayBuffer(length + 1, 1, seed=0)
    eye = np.eye(length + 1, dtype=np.float32)
    for _ in range(episodes):
        for s in range(length):
            buf.add(eye[s], [0.0], eye[s + 1], 1.0, s == length - 1, False)
    return buf


@pytest.mark.parametrize("n", [1, 4])
def test_the_td_value_learns_a_chain_to_its_closed_form(n: int) -> None:
    length, gamma = 8, 0.9
    buf = _chain(length, 5)
    td = TDValue(length + 1, gamma=gamma, members=3, hidden=32, learning_rate=3e-3, tau=0.05, seed=0)
    updates = {1: 1500, 4: 600}[n]  # n-step targets carry the value back n times as fast
    for _ in range(updates):
        td.update_from(buf, 32, n)
    states = torch.eye(length + 1)[:length]
    want = torch.tensor([(1 - gamma ** (length - s)) / (1 - gamma) for s in range(length)])
    got = td.members_value(states)
    assert got.shape == (3, length)
    torch.testing.assert_close(got.mean(0), want, atol=0.15, rtol=0)
    assert td.updates == updates


def test_each_member_fits_its_own_rows_and_the_value_is_pessimistic_over_them() -> None:
    td = TDValue(2, gamma=0.5, members=2, hidden=16, learning_rate=1e-2, tau=1.0, seed=1)
    obs = np.zeros((64, 2), dtype=np.float32)
    reward = np.r_[np.zeros(32), np.full(32, 10.0)].astype(np.float32)  # member 0: 0, member 1: 10
    zero = np.zeros(64, dtype=np.float32)  # discount 0: a plain regression on the reward
    for _ in range(400):
        td.update(obs, reward, obs, zero)
    x = torch.zeros(3, 2, dtype=torch.float64)
    vs = td.members_value(x)
    torch.testing.assert_close(vs[0], torch.zeros(3), atol=0.05, rtol=0)
    torch.testing.assert_close(vs[1], torch.full((3,), 10.0), atol=0.05, rtol=0)
    mean, std = vs.mean(0), vs.std(0, unbiased=False)
    torch.testing.assert_close(td.value(x), (mean - std).double())
    torch.testing.assert_close(td(x), -(mean - std).double())
    assert td.value(x).dtype == torch.float64
    # a view through an observation function shares the networks
    seen = td.with_observe(lambda state: state[:, :2] * 0.0)
    torch.testing.assert_close(seen.value(torch.ones(3, 5)), td.value(torch.zeros(3, 2)).float())
    assert seen.net is td.net and td.observe is None
    neutral = TDValue(2, gamma=0.5, members=2, hidden=16, pessimism=0.0)
    neutral.load_state_dict(td.state_dict())
    torch.testing.assert_close(neutral.value(x), mean.double())
    # the optimistic view: mean + c std over the same members, which it follows as they train
    up = td.optimistic(1.5)
    torch.testing.assert_close(up.value(x), (mean + 1.5 * std).double())
    torch.testing.assert_close(up(x), -(mean + 1.5 * std).double())
    assert up.net is td.net and td.pessimism == 1.0
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="optimism"):
            td.optimistic(bad)
    with pytest.raises(ValueError, match="cannot be split among 2 members"):
        td.update(obs[:3], reward[:3], obs[:3], zero[:3])


def test_the_td_targets_come_from_a_polyak_copy() -> None:
    td = TDValue(3, gamma=0.9, members=2, hidden=8, learning_rate=1e-2, tau=0.25, seed=0)
    before = [p.detach().clone() for p in td.target.parameters()]
    obs = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
    td.update(obs, np.ones(8, np.float32), obs, np.full(8, 0.9, np.float32))
    for old, new, live in zip(before, td.target.parameters(), td.net.parameters(), strict=True):
        torch.testing.assert_close(new, old + 0.25 * (live.detach() - old))
        assert not torch.equal(new, live)


def test_the_td_value_refuses_bad_settings_by_name() -> None:
    for kwargs, word in (
        (dict(gamma=0.0), "gamma"), (dict(gamma=1.5), "gamma"), (dict(gamma=0.9, tau=0.0), "tau"),
        (dict(gamma=0.9, pessimism=-1.0), "pessimism"), (dict(gamma=0.9, members=0), "members"),
    ):  # fmt: skip
        with pytest.raises(ValueError, match=word):
            TDValue(3, **kwargs)


def test_a_td_value_gets_a_short_horizon_round_the_wall() -> None:
    """The point mass behind the wall, its cost-to-go regressed into a TDValue (discount 0:
    the target is the reward): a short horizon with that terminal cost reaches the goal."""
    task = make_task("mbplan/PointObstacle-v0")
    g = torch.Generator().manual_seed(0)
    lo, hi = torch.tensor([-1.6, -1.1, -1.0, -1.0]), torch.tensor([1.6, 1.1, 1.0, 1.0])
    td = TDValue(4, gamma=0.9, members=2, hidden=128, learning_rate=3e-3, tau=1.0, seed=0, pessimism=0.0)
    for _ in range(1500):
        x = (lo + (hi - lo) * torch.rand(512, 4, generator=g)).numpy()
        td.update(x, -task.cost_to_go(torch.as_tensor(x)).numpy(), x, np.zeros(512, np.float32))
    ok, dist = _reaches_goal(task, td)
    assert ok, f"the fitted TD value should lead round the wall (ended {dist:.2f} from the goal)"


def test_policy_proposals_of_a_batch_are_each_states_own() -> None:
    """On ``(B, nx)`` states: ``(B, M, H, nu)``, state b's the one-state call's with the
    generator seeded for state b, bit for bit; a batch of one is the one-state call."""
    from mbplan.types import STATE_SEED_STRIDE

    task = make_task("mbplan/Cart1D-v0")
    actor = SquashedGaussianActor(2, 1, [16], torch.Generator().manual_seed(0))

    def make(seed):
        g = torch.Generator().manual_seed(seed)
        return policy_proposals(actor, task.dynamics, num=3, low=[-2.0], high=[1.0], generator=g)

    states = torch.tensor([[0.1, 0.0], [-0.4, 0.2], [0.3, -0.1]])
    batch = make(5)
    for _ in range(2):  # the generators go on from call to call
        got = batch(states, 4)
        assert got.shape == (3, 3, 4, 1)
        if _ == 0:
            singles = [make(5 + STATE_SEED_STRIDE * b) for b in range(3)]
        for b, one in enumerate(singles):
            assert torch.equal(got[b], one(states[b], 4))
    assert torch.equal(make(8)(states[:1], 4)[0], make(8)(states[0], 4))
