"""Many states at once: plan_batch runs each state's own search, bit for bit."""

import math

import pytest
import torch

from mbplan import CEM, ICEM, MPC, MPPI, Planner, PlanningError, RandomShooting, RolloutCost, make_task
from mbplan.mpc import BatchMPC
from mbplan.types import STATE_SEED_STRIDE, PlanResult

TASK = make_task("Pendulum-v1")
ROLL = RolloutCost(TASK.dynamics, TASK.cost)
STATES = torch.tensor([[1.0, 0.0, 0.5], [0.0, 1.0, -1.0], [-1.0, 0.0, 2.0], [0.6, 0.8, 0.0]])
PLANNERS = {
    "mppi": lambda seed: MPPI([-2.0], [2.0], 128, temperature=0.5, iterations=3, seed=seed),
    "mppi-nominal": lambda seed: MPPI([-2.0], [2.0], 64, seed=seed, keep_nominal=True, add_mean=True),
    "shooting": lambda seed: RandomShooting([-2.0], [2.0], 128, seed=seed),
    "shooting-gauss": lambda seed: RandomShooting([-2.0], [2.0], 64, sampling="gaussian", seed=seed,
                                                  include_warm_start=True),
}  # fmt: skip


class OneAtATime(Planner):
    """A planner with only a _plan: it plans one state at a time."""

    def _plan(self, objective, warm_start, horizon, rec):
        mean = self.initial_mean(warm_start, horizon)
        return PlanResult(actions=mean, cost=0.0, mean=mean, std=mean.clone())


def _same(a, b):
    assert torch.equal(a.actions, b.actions) and a.cost == b.cost
    assert torch.equal(a.mean, b.mean) and torch.equal(a.std, b.std)
    assert a.iterations == b.iterations  # every statistic of every iteration


@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_each_state_is_its_own_unbatched_search_bit_for_bit(name):
    """Bit for bit where every state's block of N rows fills whole SIMD vectors (N = 64, 128);
    otherwise a vectorised cos or atan2 may round a row's last bit by where it falls."""
    make = PLANNERS[name]
    batched = make(5)
    warm = torch.linspace(-1.5, 1.5, 4 * 8).reshape(4, 8, 1)
    singles = [make(5 + STATE_SEED_STRIDE * b) for b in range(4)]
    for step in range(3):  # consecutive plans: each state's generator goes on as a planner's would
        w = warm if step else None
        got = batched.plan_batch(lambda a: ROLL(STATES, a), w, horizon=8, batch=4)
        assert got.actions.shape == (4, 8, 1) and got.cost.shape == (4,)
        for b, single in enumerate(singles):
            want = single.plan(ROLL.objective(STATES[b]), None if w is None else w[b], horizon=8)
            _same(got.states[b], want)
            assert torch.equal(got.actions[b], want.actions)


@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_a_batch_of_one_is_the_unbatched_call(name):
    a, b = PLANNERS[name](11), PLANNERS[name](11)
    got = a.plan_batch(lambda u: ROLL(STATES[:1], u), horizon=6, batch=1)
    _same(got.states[0], b.plan(ROLL.objective(STATES[0]), horizon=6))


def test_a_states_plan_does_not_depend_on_the_others():
    others = STATES.clone()
    others[[0, 2, 3]] = torch.tensor([[0.0, -1.0, 3.0], [1.0, 0.0, -4.0], [-0.6, -0.8, 1.0]])
    one = MPPI([-2.0], [2.0], 128, seed=2).plan_batch(lambda a: ROLL(STATES, a), horizon=8, batch=4)
    two = MPPI([-2.0], [2.0], 128, seed=2).plan_batch(lambda a: ROLL(others, a), horizon=8, batch=4)
    assert torch.equal(one.actions[1], two.actions[1])
    assert not torch.equal(one.actions[0], two.actions[0])  # the states that differ plan differently


def test_the_batched_rollout_costs_each_row_as_the_unbatched_one():
    actions = torch.rand(4, 16, 5, 1, generator=torch.Generator().manual_seed(0)) * 4 - 2
    costs = ROLL(STATES, actions)
    assert costs.shape == (4, 16)
    for b in range(4):
        assert torch.equal(costs[b], ROLL(STATES[b], actions[b]))
    with pytest.raises(
        ValueError,
        match=r"or \(B, N, H, nu\) for states \(B, nx\); got actions \(4, 16, 5, 1\) and states \(3, 3\)",
    ):
        ROLL(STATES[:3], actions)


def test_bad_batches_are_refused_in_one_line():
    mppi = MPPI([-2.0], [2.0], 16, seed=0)
    with pytest.raises(ValueError, match="OneAtATime plans one state at a time"):
        OneAtATime([-2.0], [2.0]).plan_batch(lambda a: ROLL(STATES, a), horizon=4, batch=4)
    with pytest.raises(ValueError, match="horizon and batch must be positive"):
        mppi.plan_batch(lambda a: ROLL(STATES, a), horizon=4)
    with pytest.raises(ValueError, match=r"warm_start must have shape \(B, H, nu=1\)"):
        mppi.plan_batch(lambda a: ROLL(STATES, a), torch.zeros(4, 5))
    with pytest.raises(ValueError, match="differs from horizon=3"):
        mppi.plan_batch(lambda a: ROLL(STATES, a), torch.zeros(4, 5, 1), horizon=3)
    with pytest.raises(PlanningError, match=r"expected \(4, 16\)"):
        mppi.plan_batch(lambda a: a.sum(dim=(2, 3)).flatten(), horizon=4, batch=4)

    def broken(a):  # state 2's model gives NaN everywhere
        c = a.sum(dim=(2, 3))
        c[2] = math.nan
        return c

    with pytest.raises(PlanningError, match="state 2 of the batch: all 16 candidate costs are NaN or inf"):
        mppi.plan_batch(broken, horizon=4, batch=4)


def test_per_state_warm_starts_some_none_are_each_states_own():
    warm = [None, torch.full((6, 1), 0.5), None, torch.full((6, 1), -1.0)]
    got = MPPI([-2.0], [2.0], 64, seed=4, keep_nominal=True).plan_batch(lambda a: ROLL(STATES, a), warm)
    for b in range(4):
        want = MPPI([-2.0], [2.0], 64, seed=4 + STATE_SEED_STRIDE * b, keep_nominal=True)
        _same(got.states[b], want.plan(ROLL.objective(STATES[b]), warm[b], horizon=6))
    with pytest.raises(ValueError, match="per-state warm starts"):
        MPPI([-2.0], [2.0], 8).plan_batch(lambda a: ROLL(STATES, a), [None, None])


def test_each_state_matches_its_unbatched_search_to_rounding_at_any_population():
    batch = BatchMPC(ROLL, MPPI([-2.0], [2.0], 1000, seed=0), 12)
    singles = [MPC(ROLL, MPPI([-2.0], [2.0], 1000, seed=STATE_SEED_STRIDE * b), 12) for b in range(4)]
    x = STATES.clone()
    for _ in range(4):
        u = batch.act(x)
        want = torch.stack([m.act(x[b]) for b, m in enumerate(singles)])
        torch.testing.assert_close(u, want, rtol=0, atol=1e-5)
        x = TASK.dynamics(x, u)
    with pytest.raises(ValueError, match="planner OneAtATime plans one state at a time; many states at once"):
        BatchMPC(ROLL, OneAtATime([-2.0], [2.0]), 5)
    batch.reset([1])
    assert batch._plans[1] is None and batch._plans[0] is not None


def test_a_batch_beyond_max_rows_is_rolled_out_a_few_states_at_a_time():
    actions = torch.rand(4, 64, 5, 1, generator=torch.Generator().manual_seed(1)) * 4 - 2
    whole = ROLL(STATES, actions)
    for rows in (64, 130, 200):  # one, two and three states per chunk
        chunked = RolloutCost(TASK.dynamics, TASK.cost, max_rows=rows)
        torch.testing.assert_close(chunked(STATES, actions), whole, rtol=0, atol=1e-4)
    with pytest.raises(ValueError, match="max_rows must be at least 1"):
        RolloutCost(TASK.dynamics, TASK.cost, max_rows=0)


def _linear(x, u):  # no transcendental function: every row rounds alike wherever it falls
    return torch.stack([x[:, 0] + 0.1 * x[:, 1], x[:, 1] + 0.1 * u[:, 0]], dim=1)


def _quadratic(x, u, nxt):
    return nxt[:, 0] ** 2 + 0.1 * nxt[:, 1] ** 2 + 0.01 * u[:, 0] ** 2


@pytest.mark.parametrize("cls", [CEM, ICEM])
def test_cem_and_icem_plan_a_batch_each_state_with_its_own_kept_elites(cls):
    roll = RolloutCost(_linear, _quadratic)
    starts = torch.tensor([[1.0, 0.0], [-0.5, 0.3], [0.2, -1.0]])
    batch = BatchMPC(roll, cls([-1.0], [1.0], 40, iterations=3, seed=1), 7)
    singles = [
        MPC(roll, cls([-1.0], [1.0], 40, iterations=3, seed=1 + STATE_SEED_STRIDE * b), 7) for b in range(3)
    ]
    x = starts.clone()
    for step in range(6):
        if step == 3:  # system 1's episode ends: its plan and its kept elites are dropped
            batch.reset([1])
            singles[1].reset()
        u = batch.act(x)
        want = torch.stack([m.act(x[b]) for b, m in enumerate(singles)])
        assert torch.equal(u, want)
        for b, m in enumerate(singles):
            assert torch.equal(batch.last_result.states[b].actions, m.last_result.actions)
        x = _linear(x, u)
    kept = [batch.planner._kept, batch.planner._kept_states[1], batch.planner._kept_states[2]]
    for k, m in zip(kept, singles, strict=True):
        assert (k is None and m.planner._kept is None) or torch.equal(k, m.planner._kept)
    assert (kept[0] is not None) == (cls is ICEM)  # iCEM keeps elites between plans, CEM none


@pytest.mark.parametrize("cls", [CEM, ICEM, MPPI, RandomShooting])
def test_each_state_scores_its_own_proposals_beside_its_samples_only(cls):
    """Per-state proposals ``(B, M, H, nu)``: each state's search is its unbatched search
    with its own ``M`` proposals, bit for bit, and the other states' proposals never enter it."""
    roll = RolloutCost(_linear, _quadratic)
    starts = torch.tensor([[1.0, 0.0], [-0.5, 0.3], [0.2, -1.0]])
    props = torch.stack([torch.full((2, 5, 1), v) for v in (-0.8, 0.1, 0.9)])  # (3, 2, 5, 1)
    props[:, 1] *= -0.5
    make = (lambda s: cls([-1.0], [1.0], 32, iterations=2, seed=s)) if cls is not RandomShooting else (
        lambda s: cls([-1.0], [1.0], 32, seed=s))  # fmt: skip
    got = make(3).plan_batch(lambda a: roll(starts, a), horizon=5, batch=3, proposals=props)
    for b in range(3):
        want = make(3 + STATE_SEED_STRIDE * b).plan(roll.objective(starts[b]), horizon=5, proposals=props[b])
        _same(got.states[b], want)
        assert got.states[b].proposal_share == want.proposal_share is not None
    others = props.clone()
    others[[0, 2]] = 0.3  # other states' proposals changed: state 1's plan is the same
    again = make(3).plan_batch(lambda a: roll(starts, a), horizon=5, batch=3, proposals=others)
    _same(again.states[1], got.states[1])
    assert got.states[0].proposal_share is not None
    with pytest.raises(ValueError, match=r"proposals of a batch must have shape \(B=3, M, H=5, nu=1\)"):
        make(3).plan_batch(lambda a: roll(starts, a), horizon=5, batch=3, proposals=props[0])
    with pytest.raises(ValueError, match="proposals hold NaN"):
        make(3).plan_batch(lambda a: roll(starts, a), horizon=5, batch=3, proposals=props * math.nan)
    plain = make(3).plan_batch(lambda a: roll(starts, a), horizon=5, batch=3)
    assert plain.states[0].proposal_share is None  # none left behind for the next plan


def test_a_batch_mpc_with_the_policys_proposals_is_each_systems_mpc():
    """BatchMPC with policy proposals: system b is the MPC whose planner and proposals were
    seeded for it (its proposals from its own generator), step after step, bit for bit."""
    from mbplan.agents.sac.networks import SquashedGaussianActor
    from mbplan.value import policy_proposals

    roll = RolloutCost(_linear, _quadratic)
    starts = torch.tensor([[1.0, 0.0], [-0.5, 0.3], [0.2, -1.0]])
    actor = SquashedGaussianActor(2, 1, [8], torch.Generator().manual_seed(0))

    def proposals(seed):
        return policy_proposals(actor, _linear, num=3, low=[-1.0], high=[1.0],
                                generator=torch.Generator().manual_seed(seed))  # fmt: skip

    batch = BatchMPC(roll, CEM([-1.0], [1.0], 24, iterations=2, seed=1), 6, proposals=proposals(7))
    singles = [
        MPC(roll, CEM([-1.0], [1.0], 24, iterations=2, seed=1 + STATE_SEED_STRIDE * b), 6,
            proposals=proposals(7 + STATE_SEED_STRIDE * b))
        for b in range(3)
    ]  # fmt: skip
    x = starts.clone()
    for _ in range(4):
        u = batch.act(x)
        assert torch.equal(u, torch.stack([m.act(x[b]) for b, m in enumerate(singles)]))
        for b, m in enumerate(singles):
            assert batch.last_result.states[b].proposal_share == m.last_result.proposal_share
        x = _linear(x, u)
    # reseed: system 2 from now on is a fresh MPC whose parts were all given seed 99
    batch.seed_offsets = (0, 0)
    batch.reset([2])
    batch.reseed(2, 99)
    fresh = MPC(roll, CEM([-1.0], [1.0], 24, iterations=2, seed=99), 6, proposals=proposals(99))
    for _ in range(2):
        u = batch.act(x)
        assert torch.equal(u[2], fresh.act(x[2]))
        x = _linear(x, u)


def test_mpc_refuses_a_batch_of_states_in_one_line_naming_batch_mpc():
    mpc = MPC(ROLL, MPPI([-2.0], [2.0], 16, seed=0), 5)
    refused = r"MPC.act takes one measured state \(nx,\), got \(4, 3\); many states"
    with pytest.raises(ValueError, match=refused):
        mpc.act(STATES)
    assert mpc.act(STATES[:1]).shape == (1,)  # one state in a row of one is still one state


def test_every_malformed_batch_argument_is_named_and_every_wellformed_one_plans():
    """The argument checks of plan_batch, each bound from both sides (the mutation run of
    base.py found them untested one by one), past CPython's cached small ints too."""

    def flat(a):
        return a.sum(dim=(2, 3))

    p = MPPI([-1.0], [1.0], 8, seed=0)
    w = torch.zeros(3, 1)
    # per-state warm starts: two lengths, a batch other than their count, none at all
    for starts, kw in (([w, torch.zeros(4, 1)], {}), ([w, w], {"batch": 1}), ([w, w], {"batch": 3})):
        with pytest.raises(ValueError, match="per-state warm starts"):
            p.plan_batch(flat, starts, **kw)
    with pytest.raises(ValueError, match="at least one state"):
        p.plan_batch(flat, [], horizon=3)
    assert p.plan_batch(flat, [w], batch=1).actions.shape == (1, 3, 1)  # one state is a batch
    assert p.plan_batch(flat, [w, None], batch=2).actions.shape == (2, 3, 1)
    # no warm start: a horizon and a batch of at least 1, each named when missing or below
    for horizon, b in ((None, 2), (0, 2), (3, 0), (3, None), (-1, 2), (3, -1)):
        with pytest.raises(ValueError, match="horizon and batch must be positive"):
            p.plan_batch(flat, horizon=horizon, batch=b)
    assert p.plan_batch(flat, horizon=1, batch=1).actions.shape == (1, 1, 1)
    # a (B, H, nu) warm start: its rank, its width, no states, another horizon or batch
    for ws in (torch.zeros(2, 3), torch.zeros(2, 3, 1, 1), torch.zeros(2, 3, 2), torch.zeros(0, 3, 1)):
        with pytest.raises(ValueError, match=r"warm_start must have shape \(B, H, nu=1\)"):
            p.plan_batch(flat, ws)
    wide = MPPI([-1.0, -1.0], [1.0, 1.0], 8, seed=0)
    with pytest.raises(ValueError, match=r"warm_start must have shape \(B, H, nu=2\)"):
        wide.plan_batch(flat, torch.zeros(2, 3, 1))
    for kw in ({"horizon": 2}, {"horizon": 4}, {"batch": 1}, {"batch": 3}):
        with pytest.raises(ValueError, match=r"warm_start \(2, 3, 1\) differs from"):
            p.plan_batch(flat, torch.zeros(2, 3, 1), **kw)
    assert p.plan_batch(flat, torch.zeros(1, 3, 1), horizon=3, batch=1).actions.shape == (1, 3, 1)
    # 300 states, a horizon and a width of 300: sizes compared by value, not identity
    widest = MPPI([-1.0] * 300, [1.0] * 300, 4, seed=0)
    extra = torch.zeros(2, 1, 2, 300)
    got = widest.plan_batch(flat, torch.zeros(2, 2, 300), horizon=2, batch=2, proposals=extra)
    assert got.actions.shape == (2, 2, 300)
    extra = torch.zeros(300, 1, 2, 1)
    got = p.plan_batch(flat, torch.zeros(300, 2, 1), horizon=2, batch=300, proposals=extra)
    assert got.actions.shape == (300, 2, 1)
    assert p.plan_batch(flat, torch.zeros(2, 300, 1), horizon=300, batch=2).actions.shape == (2, 300, 1)
    assert p.plan_batch(flat, [w] * 300, batch=300).actions.shape == (300, 3, 1)
    # proposals of a batch: their rank and their number of states, from both sides
    for shape in ((2, 3, 1), (2, 1, 3, 1, 1), (1, 1, 3, 1), (3, 1, 3, 1)):
        with pytest.raises(ValueError, match=r"proposals of a batch must have shape \(B=2"):
            p.plan_batch(flat, horizon=3, batch=2, proposals=torch.zeros(shape))
    # costs: one per state and candidate, a tensor; fewer or a list is refused by name
    for wrong in (lambda a: flat(a)[:, :-1], lambda a: flat(a)[:-1], lambda a: flat(a)[None]):
        with pytest.raises(PlanningError, match=r"objective returned costs of shape \("):
            p.plan_batch(wrong, horizon=3, batch=2)
    with pytest.raises(PlanningError, match="objective returned costs of shape list"):
        p.plan_batch(lambda a: flat(a).tolist(), horizon=3, batch=2)


def test_a_planners_batch_buffer_follows_the_batch_the_horizon_and_the_population():
    """The buffer a batch draws into is remade whenever the batch, the horizon or the
    population changes, in either direction: each state's plan stays its own unbatched
    search's, bit for bit (N fills whole SIMD vectors)."""
    # B, H, N: the population up and down at one batch and horizon, then the batch, the horizon
    steps = [(2, 5, 64), (2, 5, 128), (2, 5, 32), (3, 5, 32), (1, 5, 32), (1, 4, 32), (1, 6, 32)]
    batch = MPPI([-2.0], [2.0], 64, seed=0)
    singles = [MPPI([-2.0], [2.0], 64, seed=STATE_SEED_STRIDE * b) for b in range(3)]
    for b, h, n in steps:
        batch.num_samples = n
        got = batch.plan_batch(ROLL.objective(STATES[:b]), horizon=h, batch=b)
        for i in range(b):
            singles[i].num_samples = n
            want = singles[i].plan(ROLL.objective(STATES[i]), horizon=h)
            assert torch.equal(got.actions[i], want.actions), (b, h, n, i)


def test_a_state_with_fewer_samples_is_padded_with_copies_of_its_last():
    from mbplan.planners.base import _BatchBuffer, _pad

    s = torch.arange(2 * 3 * 2, dtype=torch.float32).reshape(2, 3, 2)  # (H 2, m 3, nu 2)
    padded = _pad(s, 10)
    assert padded.shape == (2, 10, 2) and torch.equal(padded[:, :3], s)
    assert torch.equal(padded[:, 3:], s[:, -1:].expand(-1, 7, -1))
    buf = _BatchBuffer(2, 2, 2, torch.device("cpu"), torch.float32)
    both = buf.gather([s, torch.zeros(2, 10, 2)])
    assert both.shape == (2, 2, 10, 2) and torch.equal(both[0], padded) and not both[1].any()
    assert buf.memory_of(4).shape == (2, 2, 4, 2) and buf.memory_of(3).shape == (2, 2, 3, 2)
    drawn = [buf.slot(i)(3).normal_() for i in range(2)]
    assert buf.gather(drawn) is buf.memory  # drawn in place: the buffer itself, not a copy
    # samples of a slot's shape made elsewhere (a discrete space's are rounded from the
    # uniforms drawn in place): what the objective sees are they, not the buffer
    seen = []

    def objective(a):
        seen.append(a.clone())
        return a.sum(dim=(2, 3))

    RandomShooting([0], [2], 16, discrete=True, seed=0).plan_batch(objective, horizon=3, batch=2)
    assert torch.equal(seen[0], seen[0].round()) and set(seen[0].unique().tolist()) == {0.0, 1.0, 2.0}
    # a state whose horizon or width equals the most samples is still padded to them
    for short, full in (((10, 3, 2), (10, 10, 2)), ((2, 3, 10), (2, 10, 10))):
        got = _BatchBuffer(2, short[0], short[2], torch.device("cpu"), torch.float32).gather(
            [torch.ones(short), torch.zeros(full)]
        )
        assert got.shape == (2, *full) and bool(got[0].eq(1).all())


def test_mppis_control_cost_in_a_batch_is_each_states_own():
    """With Williams et al.'s control cost MPPI plans a batch state by state (its term is
    per state): each state's plan is its unbatched one's, for any positive weight."""
    warm = torch.tensor([[[0.3], [-0.2], [0.1]], [[-0.5], [0.4], [0.2]]])
    for gamma in (0.5, 2.0):
        batch = MPPI([-2.0], [2.0], 64, control_cost_weight=gamma, seed=0)
        singles = [
            MPPI([-2.0], [2.0], 64, control_cost_weight=gamma, seed=STATE_SEED_STRIDE * b) for b in range(2)
        ]
        got = batch.plan_batch(ROLL.objective(STATES[:2]), warm)
        for b, single in enumerate(singles):
            assert torch.equal(got.actions[b], single.plan(ROLL.objective(STATES[b]), warm[b]).actions)
