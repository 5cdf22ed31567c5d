import numpy as np
import pytest
import torch

import mbplan
from mbplan.models import DynamicsModel, Regressor
from mbplan.rollout import TrajectorySampler


class OffsetEnsemble(Regressor):
    """Member e predicts the delta ``offsets[e]`` (any input) with variance ``variances[e]``."""

    def __init__(self, offsets, variances, elites=None):
        self.offsets = torch.tensor(offsets, dtype=torch.float32)
        self.variances = torch.tensor(variances, dtype=torch.float32)
        self.in_dim, self.out_dim, self.num_members = 2, 1, len(offsets)
        self._elites = elites
        self.calls = []

    @property
    def elites(self):
        return list(range(self.num_members)) if self._elites is None else self._elites

    def fit(self, x, y, **kwargs):
        raise NotImplementedError

    def predict(self, x):
        self.calls.append(tuple(x.shape))
        if x.ndim == 2:
            x = x.unsqueeze(0).expand(self.num_members, -1, -1)
        e, b, _ = x.shape
        mean = self.offsets.view(e, 1, 1).expand(e, b, 1).clone()
        return mean, self.variances.view(e, 1, 1).expand(e, b, 1).clone()


def final_state_cost(x, u, nxt):
    return torch.zeros(x.shape[0])


def sampler(offsets, variances, propagation, particles=4, **kw):
    model = DynamicsModel(OffsetEnsemble(offsets, variances, kw.pop("elites", None)), 1, 1)
    terminal = kw.pop("terminal_cost", lambda x: x[:, 0])  # the final state itself
    return TrajectorySampler(
        model,
        final_state_cost,
        num_particles=particles,
        propagation=propagation,
        terminal_cost=terminal,
        **kw,
    )


ACTIONS = torch.zeros(3, 5, 1)  # N = 3 sequences, H = 5


class Sequences:
    """A whole-sequence model for SequenceRolloutCost: ``x_t = x_0 + sum of the actions so far``."""

    def rollout_sequences(self, state, actions):
        return state.reshape(1, 1, -1).to(torch.float64) + actions.cumsum(dim=1).to(torch.float64)


def integrator(x, u):
    """``x' = x + u``: a known model for the rollouts' own tests."""
    return x + u


def test_tsinf_binds_each_particle_to_one_member():
    pc = sampler([1.0, -1.0], [0.0, 0.0], "tsinf").particle_costs(torch.zeros(1), ACTIONS)
    assert pc.shape == (3, 4)
    assert set(pc.flatten().tolist()) <= {5.0, -5.0}
    assert torch.all((pc == 5.0).sum(dim=1) == 2)  # each sequence: half its particles per member


def test_ts1_redraws_the_member_every_step():
    pc = sampler([1.0, -1.0], [0.0, 0.0], "ts1", particles=50, seed=1).particle_costs(torch.zeros(1), ACTIONS)
    values = set(pc.flatten().tolist())
    assert values <= {-5.0, -3.0, -1.0, 1.0, 3.0, 5.0}
    assert len(values) >= 4


def test_mean_and_expectation_propagation():
    mean = sampler([1.0, -1.0], [0.0, 0.0], "mean", particles=20)
    assert mean.num_particles == 1
    assert torch.equal(mean(torch.zeros(1), ACTIONS), torch.zeros(3))
    exp = sampler([1.0, -1.0], [0.0, 0.0], "expectation", particles=400, seed=0)
    pc = exp.particle_costs(torch.zeros(1), ACTIONS)
    # each step adds N(0, 1) (the members' spread): the final state has variance 5
    assert abs(pc.mean().item()) < 0.3
    assert pc.var().item() == pytest.approx(5.0, rel=0.15)


def test_aleatoric_noise_is_sampled_per_member():
    pc = sampler([0.0, 0.0], [4.0, 4.0], "tsinf", particles=500, seed=0).particle_costs(
        torch.zeros(1), ACTIONS
    )
    assert pc.var().item() == pytest.approx(4.0 * 5, rel=0.15)


def test_risk_penalises_spread_and_elites_are_used():
    state = torch.zeros(1)
    plain = sampler([1.0, -1.0], [0.0, 0.0], "tsinf")(state, ACTIONS)
    risky = sampler([1.0, -1.0], [0.0, 0.0], "tsinf", risk=2.0)(state, ACTIONS)
    assert torch.allclose(plain, torch.zeros(3))
    assert torch.allclose(risky, torch.full((3,), 10.0))  # 2 * std of {+5, -5}
    only_first = sampler([1.0, -1.0, 7.0], [0.0, 0.0, 0.0], "tsinf", elites=[0])(state, ACTIONS)
    assert torch.allclose(only_first, torch.full((3,), 5.0))


def test_particles_not_divisible_by_members_are_padded():
    s = sampler([1.0, -1.0, 0.0], [0.0, 0.0, 0.0], "tsinf", particles=5)
    pc = s.particle_costs(torch.zeros(1), torch.zeros(7, 2, 1))  # 35 rows, 3 members
    assert pc.shape == (7, 5)
    assert set(pc.flatten().tolist()) <= {2.0, -2.0, 0.0}
    assert s.model.regressor.calls[-1] == (3, 14, 2)  # 7 sequences x at most 2 particles


def test_termination_and_seeded_determinism():
    s = sampler([1.0, 1.0], [0.0, 0.0], "tsinf", terminated=lambda x: x[:, 0] >= 2, terminal_cost=None)
    s.cost = lambda x, u, nxt: torch.ones(x.shape[0])
    assert torch.equal(s(torch.zeros(1), ACTIONS), torch.full((3,), 2.0))  # steps 1 and 2 only
    a = sampler([1.0, -1.0], [1.0, 1.0], "ts1", seed=5)(torch.zeros(1), ACTIONS)
    b = sampler([1.0, -1.0], [1.0, 1.0], "ts1", seed=5)(torch.zeros(1), ACTIONS)
    assert torch.equal(a, b)
    with pytest.raises(ValueError, match="unknown propagation"):
        sampler([1.0], [0.0], "ts2")


def test_mpc_plans_through_a_learned_model():
    """MPC with a DynamicsModel uses trajectory sampling and reaches the Cart1D target."""
    task = mbplan.make_task("mbplan/Cart1D-v0", push=0.0)
    env = task.make_env()
    rng = np.random.default_rng(0)
    obs_l, act_l, next_l = [], [], []
    for ep in range(20):
        obs, _ = env.reset(seed=ep)
        for _ in range(50):
            a = rng.uniform(-1, 1, size=1).astype(np.float32)
            nxt, *_ = env.step(a)
            obs_l.append(obs)
            act_l.append(a)
            next_l.append(nxt)
            obs = nxt
    lin = mbplan.models.LinearEnsemble(3, 2, num_members=5, degree=1)
    model = DynamicsModel(lin, 2, 1)
    model.fit(np.array(obs_l), np.array(act_l), np.array(next_l))
    planner = mbplan.CEM(env.action_space.low, env.action_space.high, 100, iterations=4, seed=0)
    mpc = mbplan.MPC.for_model(model, task.cost, planner, 30, num_particles=5, propagation="ts1")
    assert isinstance(mpc.rollout, TrajectorySampler)
    obs, _ = env.reset(seed=0)
    for _ in range(50):
        obs, *_ = env.step(mpc.act(obs))
    assert abs(obs[0] - 1.0) < 0.1


def test_member_groups_gather_each_members_rows_and_put_them_back():
    from mbplan.models.ensemble import member_groups

    member = torch.tensor([2, 0, 2, 2, 1, 0, 2])
    idx, valid = member_groups(member, 4)
    assert idx.shape == valid.shape == (4, 4)  # E members, the largest group's rows
    assert valid.sum(1).tolist() == [2, 1, 4, 0]  # member 3 has no rows: all padding
    assert idx[0, :2].tolist() == [1, 5] and idx[2].tolist() == [0, 2, 3, 6]  # in row order
    rows = torch.arange(7.0).unsqueeze(1) * 10
    out = torch.empty_like(rows)
    out[idx[valid]] = (rows[idx] + member.unsqueeze(1)[idx] * 0)[valid]  # a member-wise map, then back
    assert torch.equal(out, rows)
    assert bool((member[idx[valid]] == torch.arange(4).unsqueeze(1).expand(4, 4)[valid]).all())


def test_rollout_py_survivors_the_seed_and_a_single_sequence():
    """The rollout.py mutants its mutation session let live so far (docs/testing.md)."""
    # the sampler's own generator takes the seed it is given (member draws and noise)
    noisy = [[0.0, 0.0], [1.0, 1.0]]

    def costs(**kw):
        return sampler(noisy[0], noisy[1], "ts1", particles=8, **kw).particle_costs(torch.zeros(1), ACTIONS)

    assert torch.equal(costs(seed=1), costs(seed=1)) and not torch.equal(costs(seed=1), costs(seed=2))
    # no seed is the default seed
    assert torch.equal(costs(seed=None), costs())
    # rollout_states takes one (H, nu) sequence as well as a batch, the start state first
    from mbplan.rollout import rollout_states

    one = rollout_states(integrator, torch.tensor([1.0]), torch.ones(4, 1))
    assert one.shape == (5, 1) and one[:, 0].tolist() == [1.0, 2.0, 3.0, 4.0, 5.0]
    batch = rollout_states(integrator, torch.tensor([1.0]), torch.ones(1, 4, 1))
    assert torch.equal(batch[0], one)
    for bad in (torch.ones(4), torch.ones(1, 1, 4, 1)):  # one step's action, a 4-d batch: named
        with pytest.raises(ValueError, match=r"\(N, H, nu\) or \(H, nu\)"):
            rollout_states(integrator, torch.tensor([1.0]), bad)
    # one particle is allowed; the risk term counts from two particles on
    assert sampler(noisy[0], noisy[1], "ts1", particles=1).particle_costs(torch.zeros(1), ACTIONS).shape == (
        3,
        1,
    )
    two = sampler(noisy[0], noisy[1], "ts1", particles=2, seed=3)
    risky = sampler(noisy[0], noisy[1], "ts1", particles=2, seed=3, risk=1.0)
    pc = two.particle_costs(torch.zeros(1), ACTIONS)
    assert torch.allclose(risky(torch.zeros(1), ACTIONS), pc.mean(dim=1) + pc.std(dim=1, unbiased=False))


def test_rollout_py_survivors_optimism_names_shapes_and_termination():
    """More of rollout.py's surviving mutants (docs/testing.md): each assertion kills one."""
    from mbplan.rollout import Rollout, RolloutCost, SequenceRolloutCost, rollout_states

    with pytest.raises(TypeError):
        Rollout()  # abstract: a rollout must say how it costs sequences

    x0 = torch.zeros(1)
    # an optimistic (negative) risk subtracts the particles' spread: PETS's exploration setting
    two = sampler([1.0, -1.0], [1.0, 1.0], "tsinf", seed=3)
    pc = two.particle_costs(x0, ACTIONS)
    for risk in (-0.5, -1.0):
        bold = sampler([1.0, -1.0], [1.0, 1.0], "tsinf", seed=3, risk=risk)
        assert torch.allclose(bold(x0, ACTIONS), pc.mean(dim=1) + risk * pc.std(dim=1, unbiased=False))
    # one sequence alone gets its risk term and its spread reported; two particles are a spread
    for n, particles in ((1, 4), (3, 2)):
        acts = torch.zeros(n, 5, 1)
        plain = sampler([1.0, -1.0], [0.0, 0.0], "tsinf", particles=particles, seed=3)
        risky = sampler([1.0, -1.0], [0.0, 0.0], "tsinf", particles=particles, seed=3, risk=1.0)
        pcs = plain.particle_costs(x0, acts)  # +-5 on the two members' particles: std 5
        assert torch.allclose(risky(x0, acts), pcs.mean(dim=1) + 5.0)
        assert risky.last_particle_std == pytest.approx(5.0)
    # TS-1 redraws each particle's member every step, each sequence's particles still spread evenly
    one_step = sampler([1.0, -1.0], [0.0, 0.0], "ts1", particles=4, seed=0).particle_costs(
        x0, torch.zeros(50, 1, 1)
    )
    assert torch.all((one_step == 1.0).sum(dim=1) == 2)
    with pytest.raises(ValueError, match="num_particles"):
        sampler([1.0], [0.0], "ts1", particles=0)
    # with no risk, infinite particle costs stay infinite (0 * the NaN spread must not be added)
    inf = sampler([float("inf")] * 2, [0.0, 0.0], "tsinf")(x0, ACTIONS)
    assert torch.all(torch.isposinf(inf))
    # a propagation named at run time (from a command line) is the same propagation
    for name in ("mean", "tsinf"):
        built = "".join(list(name))
        a = sampler([1.0, -1.0], [1.0, 1.0], name, seed=5).particle_costs(x0, ACTIONS)
        b = sampler([1.0, -1.0], [1.0, 1.0], built, seed=5).particle_costs(x0, ACTIONS)
        assert built is not name and torch.equal(a, b)

    def cost(x, u, nxt):
        return nxt[:, 0]

    # actions must be (N, H, nu): a single sequence or a 4-d batch is named, not broadcast
    rollouts = (RolloutCost(integrator, cost), SequenceRolloutCost(Sequences(), cost), two.particle_costs)
    for rollout in rollouts:
        for bad in (torch.zeros(5, 1), torch.zeros(2, 3, 5, 1)):
            with pytest.raises(ValueError, match=r"\(N, H, nu\)"):
                rollout(x0, bad)
    # a dynamics that returns a bigger state than it took is named
    with pytest.raises(ValueError, match="a state must come out as it went in"):
        RolloutCost(lambda x, u: torch.cat([x, u], dim=1), cost)(x0, torch.zeros(2, 3, 1))
    # the options are keyword-only: a third positional argument is an error, not a terminal cost
    with pytest.raises(TypeError):
        RolloutCost(integrator, cost, lambda x: x[:, 0])  # type: ignore[misc]
    # rollout_states from a state of two entries
    states = rollout_states(integrator, torch.tensor([1.0, 2.0]), torch.ones(3, 1))
    assert states.shape == (4, 2) and states[-1].tolist() == [4.0, 5.0]
    # a sequence model's terminal cost counts only where no step terminated
    seq = SequenceRolloutCost(
        Sequences(), cost, terminal_cost=lambda x: 100.0 + 0 * x[:, 0], terminated=lambda x: x[:, 0] > 1.5
    )
    acts = torch.tensor([[[1.0], [1.0], [1.0]], [[0.1], [0.1], [0.1]]])  # the first passes 1.5 at step 2
    torch.testing.assert_close(seq(x0, acts), torch.tensor([1.0 + 2.0, 0.1 + 0.2 + 0.3 + 100.0]))


def test_rollout_py_survivors_of_the_rerun_defaults_keywords_one_particle_and_the_offset():
    """The rollout.py mutants the 2026-12-18 rerun let live (docs/testing.md): each assertion kills one."""
    from mbplan.rollout import SequenceRolloutCost

    x0 = torch.zeros(1)
    model = DynamicsModel(OffsetEnsemble([1.0, -1.0], [0.0, 0.0]), 1, 1)
    # PETS's default: 20 particles a sequence
    assert TrajectorySampler(model, final_state_cost).num_particles == 20

    # the options of the sequence and the ensemble rollouts are keyword-only too
    with pytest.raises(TypeError):
        SequenceRolloutCost(Sequences(), final_state_cost, lambda x: x[:, 0])  # type: ignore[misc]
    with pytest.raises(TypeError):
        TrajectorySampler(model, final_state_cost, 20)  # type: ignore[misc]
    # one particle has no spread: with a risk, an infinite cost stays infinite (not inf + NaN),
    # and the reported spread is 0 even where every sequence's cost is infinite
    for propagation, particles in (("mean", 4), ("tsinf", 1), ("ts1", 1)):
        s = sampler([float("inf")] * 2, [0.0, 0.0], propagation, particles=particles, risk=1.0)
        assert torch.all(torch.isposinf(s(x0, ACTIONS))), propagation
        assert s.last_particle_std == 0.0, propagation
    # TS-inf's offset is uniform over the elites: one particle's member, drawn afresh per plan
    one = sampler([0.0, 1.0, 2.0], [0.0, 0.0, 0.0], "tsinf", particles=1, seed=0)
    members = [int(one.particle_costs(x0, torch.zeros(1, 1, 1))[0, 0]) for _ in range(600)]
    counts = np.bincount(members, minlength=3)
    # within 5 sigma of 200 each; an offset drawn from -1 would give member 2 half the draws
    assert counts.sum() == 600 and np.all(np.abs(counts - 200) < 60), counts


def _ensemble_sampler(propagation, particles, seed, elites=None):
    """A small untrained probabilistic ensemble (5 members, 2 of them outside the elites
    when ``elites`` is given) through a cost with a reduction, as PETS plans with."""
    from mbplan.models import ProbabilisticEnsemble

    net = ProbabilisticEnsemble(4, 3, num_members=5, hidden=16, depth=2, seed=3)
    if elites is not None:
        net._elites = list(elites)  # as a holdout would choose them
    model = DynamicsModel(net, 3, 1)

    def cost(x, u, nxt):
        return (nxt**2).sum(dim=1) + 0.1 * (u**2).sum(dim=1)

    ends = dict(terminal_cost=lambda x: x[:, 0].abs(), terminated=lambda x: x[:, 1] > 3.0)
    return TrajectorySampler(model, cost, num_particles=particles, propagation=propagation, seed=seed, **ends)


CASES = [
    ("tsinf", 5, None),
    ("tsinf", 7, [0, 2, 4]),
    ("ts1", 4, None),
    ("expectation", 3, None),
    ("mean", 1, None),
]


@pytest.mark.parametrize("propagation, particles, elites", CASES)
def test_a_batch_of_one_is_the_unbatched_call_bit_for_bit(propagation, particles, elites):
    g = torch.Generator().manual_seed(0)
    state, actions = torch.randn(3, generator=g), torch.rand(6, 8, 1, generator=g) * 2 - 1
    single, batched = (_ensemble_sampler(propagation, particles, 11, elites) for _ in range(2))
    for _ in range(3):  # the generators go on alike from call to call
        want = single(state, actions)
        got = batched(state[None], actions[None])
        assert got.shape == (1, 6) and torch.equal(got[0], want)
        assert batched.last_particle_stds == [single.last_particle_std]


@pytest.mark.parametrize("propagation, particles, elites", CASES)
def test_each_state_of_a_batch_is_sampled_as_its_own_unbatched_call(propagation, particles, elites):
    """State b draws from a generator seeded with seed + 7919 b, as a sampler of its own
    would; its costs are that sampler's (to the last bits a larger product may round
    otherwise), and they do not move when the other states change."""
    from mbplan.types import STATE_SEED_STRIDE

    g = torch.Generator().manual_seed(1)
    states, actions = torch.randn(4, 3, generator=g), torch.rand(4, 6, 8, 1, generator=g) * 2 - 1
    batched = _ensemble_sampler(propagation, particles, 5, elites)
    singles = [_ensemble_sampler(propagation, particles, 5 + STATE_SEED_STRIDE * b, elites) for b in range(4)]
    for _ in range(2):
        got = batched(states, actions)
        for b, single in enumerate(singles):
            torch.testing.assert_close(got[b], single(states[b], actions[b]), rtol=1e-5, atol=1e-5)
    # the same batch again from fresh samplers, with state 3 changed: states 0-2 unchanged
    first, second = (_ensemble_sampler(propagation, particles, 5, elites) for _ in range(2))
    other_states, other_actions = states.clone(), actions.clone()
    other_states[3] += 10.0
    other_actions[3] = -other_actions[3]
    a, b = first(states, actions), second(other_states, other_actions)
    assert torch.equal(a[:3], b[:3]) and not torch.equal(a[3], b[3])


def test_batch_mpc_plans_many_states_through_a_learned_ensemble():
    from mbplan.mpc import BatchMPC

    sampler = _ensemble_sampler("tsinf", 5, 0)
    planner = mbplan.CEM([-1.0], [1.0], 40, iterations=2, seed=2)
    mpc = BatchMPC(sampler, planner, horizon=6)
    actions = mpc.act(np.zeros((3, 3), dtype=np.float32))
    assert actions.shape == (3, 1) and np.all(np.abs(actions) <= 1.0)
    assert len(sampler.last_particle_stds) == 3
    mpc.reset([1])
    assert mpc.act(np.ones((3, 3), dtype=np.float32)).shape == (3, 1)


def test_a_batch_too_large_for_one_pass_is_propagated_a_few_states_at_a_time():
    g = torch.Generator().manual_seed(2)
    states, actions = torch.randn(5, 3, generator=g), torch.rand(5, 6, 8, 1, generator=g) * 2 - 1
    whole = _ensemble_sampler("tsinf", 5, 9)
    chunked = _ensemble_sampler("tsinf", 5, 9)
    chunked.max_rows = 2 * 6 * 5  # two states' particle rows per pass
    torch.testing.assert_close(chunked(states, actions), whole(states, actions), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match=r"states \(B, nx\).*got actions \(5, 6, 8, 1\) and states \(3,\)"):
        whole(states[0], actions)
    with pytest.raises(ValueError, match="max_rows"):
        TrajectorySampler(whole.model, whole.cost, max_rows=0)


@pytest.mark.parametrize("propagation, particles, elites", CASES)
@pytest.mark.parametrize("discount", [1.0, 0.9])
def test_costs_asked_a_block_of_steps_at_once_are_the_step_by_step_costs(
    monkeypatch, propagation, particles, elites, discount
):
    """The step cost and the termination asked for the whole horizon in one call, for a
    few steps at a time, or one step at a time (the rows in their order): the same
    costs to the last bit, with termination, a terminal cost and a discount, for one
    state and for a batch; a cost call is the block's steps, every row of each."""
    import math

    import mbplan.rollout as rollout

    g = torch.Generator().manual_seed(4)
    state, actions = torch.randn(3, 3, generator=g), torch.rand(3, 6, 8, 1, generator=g) * 4 - 2
    calls: dict[str, list[int]] = {}

    def sampled(name, blocks, elements):
        monkeypatch.setattr(rollout, "COST_BLOCK_ELEMENTS", elements)
        s = _ensemble_sampler(propagation, particles, 3, elites)
        s.cost_blocks, s.discount, cost = blocks, discount, s.cost
        key = [name]
        s.cost = lambda x, u, nxt: (calls.setdefault(key[0], []).append(x.shape[0]), cost(x, u, nxt))[1]
        one = s(state[0], actions[0])
        key[0] = name + " batch"
        return one, s(state, actions), s.last_particle_stds

    want = sampled("steps", False, 1 << 22)
    rows = 6 * particles  # N x P of one state
    assert calls["steps"] == [rows] * 8 and calls["steps batch"] == [3 * rows] * 8  # the rows in order
    layout = 0  # the rows as the propagation holds them: under TS-inf grouped by member, padded
    for name, steps in (("horizon", 8), ("threes", 3), ("ones", 1)):
        elements = 1 << 22 if name == "horizon" else steps * layout * 3
        got = sampled(name, True, elements)
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1]) and got[2] == want[2]
        single, batch = calls[name], calls[name + " batch"]
        if name == "horizon":
            assert len(single) == 1 and single[0] % 8 == 0
            layout = single[0] // 8
            assert layout == rows if propagation != "tsinf" else layout >= rows
        assert single == [layout * k for k in (steps,) * (8 // steps) + ((8 % steps,) if 8 % steps else ())]
        batch_layout, block = sum(batch) // 8, max(1, elements // (sum(batch) // 8 * 3))
        assert sum(batch) == 8 * batch_layout and batch_layout >= 3 * rows
        assert len(batch) == math.ceil(8 / block) and set(batch[:-1]) <= {block * batch_layout}


@pytest.mark.parametrize("blocks", [True, False])
def test_a_step_cost_or_termination_of_the_wrong_shape_is_named_in_one_line(blocks):
    sampler = _ensemble_sampler("tsinf", 5, 0)
    sampler.cost_blocks = blocks
    state, actions = torch.zeros(3), torch.zeros(4, 6, 1)
    rows = r"\d+ rows, expected \(\d+,\)"
    sampler.cost = lambda x, u, nxt: x.sum()  # a scalar for the batch
    with pytest.raises(ValueError, match=rf"^the step cost returned \(\) for a batch of {rows}$"):
        sampler(state, actions)
    sampler.cost = lambda x, u, nxt: x[:, :1]  # (B, 1)
    with pytest.raises(ValueError, match=rf"^the step cost returned \(\d+, 1\) for a batch of {rows}$"):
        sampler(state, actions)
    sampler.cost = lambda x, u, nxt: x[:, 0]
    sampler.terminated = lambda nxt: bool(nxt[0, 0] > 0)
    with pytest.raises(ValueError, match=rf"^the termination returned bool for a batch of {rows}$"):
        sampler(state, actions)
    sampler.terminated = lambda nxt: nxt[:, 0] > 10.0
    assert sampler(state, actions).shape == (4,)


def test_by_default_a_calls_steps_are_asked_together_while_they_fit_in_the_block():
    """The steps' states are held for one cost call up to 2^22 entries (16 MiB of float32):
    a call of N rows x H 5 x nx 1 asks the cost once while 5 N <= 2^22, and in blocks of
    the steps that fit past it."""
    fits = (1 << 22) // 5  # rows of a plan call whose 5 steps fit in one block
    for n, want in ((fits, [fits * 5]), (fits + 1, [(fits + 1) * 4, fits + 1])):
        s = sampler([1.0, 2.0], [0.0, 0.0], "mean", particles=1)
        calls: list[int] = []
        s.cost = lambda x, u, nxt, calls=calls: (calls.append(x.shape[0]), torch.zeros(x.shape[0]))[1]
        costs = s(torch.zeros(1), torch.zeros(n, 5, 1))
        assert calls == want and costs.shape == (n,)
        assert s.terminal_cost is not None and torch.all(costs == 7.5)  # 5 steps of the members' mean, 1.5


def test_a_call_with_no_sequence_is_refused_in_one_line():
    s = _ensemble_sampler("tsinf", 5, 0)
    one, batch = (torch.zeros(3), torch.zeros(0, 6, 1)), (torch.zeros(2, 3), torch.zeros(2, 0, 6, 1))
    for state, actions in (one, batch):
        with pytest.raises(ValueError, match=r"^actions \((2, )?0, 6, 1\) hold no sequence \(N = 0\)"):
            s(state, actions)
