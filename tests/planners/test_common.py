"""Behaviour every planner shares: bounds, shapes, invalid costs, discrete spaces."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from mbplan import CEM, ICEM, MPPI, PlanningError, RandomShooting
from tests.conftest import quadratic_objective

ALL = [RandomShooting, CEM, ICEM, MPPI]


@pytest.mark.parametrize("cls", ALL)
def test_nan_and_inf_costs_rank_last(cls):
    target = torch.full((3, 1), 0.5)
    base = quadratic_objective(target)

    def objective(actions):
        c = base(actions)
        c[::2] = float("nan")  # half the candidates are broken
        c[1::4] = float("inf")
        return c

    res = cls([-1.0], [1.0], num_samples=64, seed=0).plan(objective, horizon=3)
    assert torch.isfinite(res.actions).all()
    assert np.isfinite(res.cost)
    assert res.iterations[0].num_invalid > 0


@pytest.mark.parametrize("cls", ALL)
def test_invalid_candidates_never_win_even_where_the_valid_costs_are_worst(cls):
    # The target lies where every cost is NaN or inf: a planner that ranked them as 0
    # (or let them into its weights or elites) would plan towards it; one that ranks
    # them last stays among the valid sequences, whose mean action is <= 0.
    base = quadratic_objective(torch.full((3, 1), 0.8))

    def objective(actions):
        c = base(actions)
        bad = actions.mean(dim=(1, 2)) > 0
        c[bad] = float("nan")
        c[bad & (actions[:, 0, 0] > 0.5)] = float("inf")
        return c

    res = cls([-1.0], [1.0], num_samples=64, seed=0).plan(objective, horizon=3)
    assert res.iterations[0].num_invalid > 5
    assert float(res.actions.mean()) <= 1e-6
    assert np.isfinite(res.cost)


@pytest.mark.parametrize("cls", ALL)
def test_all_invalid_costs_raise(cls):
    with pytest.raises(PlanningError, match="NaN or inf"):
        cls([-1.0], [1.0], num_samples=16, seed=0).plan(
            lambda a: torch.full((a.shape[0],), float("nan")), horizon=2
        )


@pytest.mark.parametrize("cls", ALL)
def test_wrong_shapes_and_bounds_are_named(cls):
    with pytest.raises(ValueError, match="inverted action bounds"):
        cls([1.0, 0.0], [-1.0, 1.0])
    with pytest.raises(ValueError, match="differ in shape"):
        cls([0.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="finite"):
        cls([-np.inf], [1.0])
    planner = cls([-1.0, -1.0], [1.0, 1.0], num_samples=8, seed=0)
    with pytest.raises(ValueError, match=r"warm_start must have shape \(H, nu=2\)"):
        planner.plan(quadratic_objective(torch.zeros(3, 2)), warm_start=torch.zeros(3, 1))
    with pytest.raises(ValueError, match="horizon"):
        planner.plan(quadratic_objective(torch.zeros(3, 2)))
    with pytest.raises(PlanningError, match=r"expected \(8,\)"):
        planner.plan(lambda a: a.sum(dim=2), horizon=3)


@pytest.mark.parametrize("cls", ALL)
def test_samples_handed_to_the_objective_are_in_bounds(cls):
    low, high = torch.tensor([-0.5, 0.0]), torch.tensor([0.5, 2.0])
    seen = []

    def objective(actions):
        seen.append(actions.clone())
        return ((actions - 5.0) ** 2).sum(dim=(1, 2))  # optimum far outside

    res = cls(low, high, num_samples=32, seed=0).plan(objective, horizon=4, return_samples=True)
    for a in seen:
        assert (a >= low).all() and (a <= high).all()
    assert (res.actions >= low).all() and (res.actions <= high).all()
    assert res.samples is not None and len(res.samples) == len(seen)


def test_random_shooting_keeps_the_argmin_and_the_warm_start():
    target = torch.full((2, 1), 0.25)
    planner = RandomShooting([-1.0], [1.0], num_samples=100, seed=0)
    res = planner.plan(quadratic_objective(target), horizon=2, return_samples=True)
    costs = res.sample_costs[0]
    assert torch.equal(res.actions, res.samples[0][torch.argmin(costs)])
    # A perfect warm start is one of the candidates and therefore returned.
    res = planner.plan(quadratic_objective(target), warm_start=target)
    assert torch.equal(res.actions, target)
    assert res.cost == 0.0


def test_random_shooting_best_of_more_samples_is_better():
    objective = quadratic_objective(torch.full((5, 2), 0.3))
    costs = {
        n: np.median(
            [RandomShooting([-1, -1], [1, 1], n, seed=s).plan(objective, horizon=5).cost for s in range(5)]
        )
        for n in (10, 1000)
    }
    assert costs[1000] < 0.7 * costs[10]


def test_random_shooting_gaussian_sampling_around_the_warm_start():
    warm = torch.full((4, 1), 0.8)
    planner = RandomShooting([-1.0], [1.0], num_samples=500, sampling="gaussian", noise_std=0.05, seed=0)
    res = planner.plan(quadratic_objective(torch.zeros(4, 1)), warm_start=warm, return_samples=True)
    assert abs(res.samples[0].mean().item() - 0.8) < 0.02


def test_discrete_random_shooting_from_a_discrete_space():
    planner = RandomShooting.from_space(gym.spaces.Discrete(3, start=-1), num_samples=200, seed=0)
    target = torch.tensor([[1.0], [-1.0], [0.0]])
    res = planner.plan(quadratic_objective(target), horizon=3, return_samples=True)
    values = torch.unique(res.samples[0])
    assert set(values.tolist()) == {-1.0, 0.0, 1.0}
    assert torch.equal(res.actions, target)
    with pytest.raises(ValueError, match="gaussian"):
        RandomShooting([0], [2], discrete=True, sampling="gaussian")


def test_from_box_space_and_unsupported_space():
    space = gym.spaces.Box(-2.0, 2.0, shape=(1,), dtype=np.float32)
    assert torch.equal(MPPI.from_space(space).high, torch.tensor([2.0]))
    with pytest.raises(TypeError, match="unsupported action space"):
        CEM.from_space(gym.spaces.MultiBinary(3))


@pytest.mark.parametrize("cls", ALL)
def test_the_objective_runs_under_inference_mode_and_the_plan_comes_out_of_it(cls):
    # autograd's bookkeeping costs every eager operation of a plan; no sampling planner needs it
    base = quadratic_objective(torch.full((3, 1), 0.5))
    modes = []

    def objective(actions):
        modes.append(torch.is_inference_mode_enabled())
        return base(actions)

    planner = cls([-1.0], [1.0], num_samples=16, seed=0, keep_nominal=True)
    res = planner.plan(objective, warm_start=torch.zeros(3, 1), return_samples=True)
    assert modes and all(modes)
    tensors = [res.actions, res.mean, res.std, *res.samples, *res.sample_costs]
    assert not any(t.is_inference() for t in tensors)
    res.actions.add_(0.0)  # a caller may edit the plan in place (an inference tensor refuses)
    again = planner.plan(objective, warm_start=res.actions)  # and warm-start from it
    assert torch.isfinite(again.actions).all()


@pytest.mark.parametrize("cls", ALL)
def test_planners_never_touch_the_global_rng(cls):
    before = torch.get_rng_state()
    planner = cls([-1.0, -2.0], [1.0, 2.0], num_samples=32, seed=0)
    planner.plan(quadratic_objective(torch.zeros(4, 2)), horizon=4)
    planner.plan(quadratic_objective(torch.zeros(4, 2)), warm_start=torch.zeros(4, 2), horizon=4)
    assert torch.equal(torch.get_rng_state(), before)


def test_cem_smoothing_keeps_alpha_of_the_previous_mean():
    # one iteration from the centre of the bounds: the same samples and elites for any
    # alpha (same seed), so mu_alpha = alpha * centre + (1 - alpha) * mu_elite exactly
    objective = quadratic_objective(torch.full((5, 1), 0.6))
    plans = {
        a: CEM([-1.0], [1.0], num_samples=50, iterations=1, alpha=a, seed=3)
        .plan(objective, horizon=5)
        .actions
        for a in (0.0, 0.5)
    }
    assert float(plans[0.0].mean()) > 0.1  # the elites moved towards the target
    assert torch.allclose(plans[0.5], 0.5 * plans[0.0], atol=1e-6)


def test_base_planner_edges_the_mutation_run_of_base_py_found_untested():
    # horizon 0 is refused like a missing one
    with pytest.raises(ValueError, match="horizon must be a positive int"):
        CEM([-1.0], [1.0], num_samples=8, seed=0).plan(quadratic_objective(torch.zeros(1, 1)), horizon=0)
    # a std of exactly zero, or below, is refused; one value for two dimensions is fine
    for bad in (0.0, -0.5, [0.5, 0.0]):
        with pytest.raises(ValueError, match="std must be positive and finite"):
            MPPI([-1.0, -1.0], [1.0, 1.0], 8, noise_std=bad, seed=0).plan(
                lambda a: a.sum(dim=(1, 2)), horizon=2
            )
    planner = MPPI([-1.0, -1.0], [1.0, 1.0], 8, noise_std=[0.5], seed=0)
    assert torch.equal(planner.std_tensor([0.5], 0.25, 3), torch.full((3, 2), 0.5))
    # bounds: shapes must agree whichever is longer; a discrete space may be one action
    # wide (low == high) but not inverted; the centre is the midpoint
    with pytest.raises(ValueError):
        CEM([-1.0, -1.0, -1.0], [1.0, 1.0], 8)
    RandomShooting([2], [2], 4, discrete=True)
    with pytest.raises(ValueError):
        RandomShooting([3], [2], 4, discrete=True)
    assert torch.equal(CEM([0.0, -4.0], [2.0, 2.0], 8).center, torch.tensor([1.0, -1.0]))
    assert torch.equal(CEM([-1.0], [2.0], 8).center, torch.tensor([0.5]))  # not floored: (-1 + 2) // 2 is 0
    # a Discrete space that starts elsewhere than 0 keeps its n values
    shifted = RandomShooting.from_space(gym.spaces.Discrete(5, start=2), num_samples=4)
    assert shifted.low.tolist() == [2.0] and shifted.high.tolist() == [6.0]

    # shapes named: a 2-D std, a std of the wrong length, a 1-D warm start, a warm start
    # of the wrong length, proposals without their batch axis, a 2-D Box, empty bounds,
    # continuous bounds with no room between them
    two = MPPI([-1.0, -1.0], [1.0, 1.0], 8, seed=0)
    with pytest.raises(ValueError, match="std must be a scalar or have shape"):
        two.std_tensor(torch.ones(2, 2), 0.25, 3)
    with pytest.raises(ValueError, match="std must be a scalar or have shape"):
        two.std_tensor(torch.ones(3), 0.25, 3)
    flat = lambda a: a.sum(dim=(1, 2))  # noqa: E731
    with pytest.raises(ValueError, match="warm_start"):
        two.plan(flat, warm_start=torch.zeros(4))
    with pytest.raises(ValueError, match="warm_start has 3 steps but horizon=5"):
        two.plan(flat, warm_start=torch.zeros(3, 2), horizon=5)
    with pytest.raises(ValueError, match="proposals"):
        two.plan(flat, horizon=3, proposals=torch.zeros(3, 2))
    with pytest.raises(ValueError):
        CEM.from_space(gym.spaces.Box(-1.0, 1.0, shape=(2, 2)))
    with pytest.raises(ValueError):
        CEM([], [], 8)
    with pytest.raises(ValueError):
        CEM([1.0], [1.0], 8)
    # per-dimension bounds are each dimension's own (the scalar fast path only where all agree)
    lopsided = RandomShooting([0.0, -1.0], [1.0, 1.0], 512, seed=0)
    seen = lopsided.plan(flat, horizon=2, return_samples=True).samples[0]
    assert seen[..., 0].min() >= 0.0 and seen[..., 1].min() < -0.5

    # the stats count the invalid candidates exactly
    def three_nan(a):
        c = a.sum(dim=(1, 2)).clone()
        c[:3] = float("nan")
        return c

    res = RandomShooting([-1.0], [1.0], 8, seed=0).plan(three_nan, horizon=2)
    assert res.iterations[0].num_invalid == 3


def test_keep_nominal_keeps_a_warm_start_that_beats_the_new_plan():
    target = torch.full((4, 1), 0.9)
    objective = quadratic_objective(target)
    # CEM's refit mean of a handful of samples cannot beat a warm start on the target
    planner = CEM([-1.0], [1.0], 4, iterations=1, seed=0, keep_nominal=True)
    res = planner.plan(objective, warm_start=target.clone())
    assert res.kept_nominal and torch.equal(res.actions, target)
    assert res.nominal_cost == pytest.approx(0.0, abs=1e-9)
    # a warm start worse than the plan is not kept
    bad = torch.full((4, 1), -1.0)
    res = CEM([-1.0], [1.0], 256, iterations=3, seed=0, keep_nominal=True).plan(objective, warm_start=bad)
    assert not res.kept_nominal and not torch.equal(res.actions, bad)


def test_from_settings_defaults_and_the_abstract_base():
    from mbplan.planners import Planner

    space = gym.spaces.Box(-1.0, 1.0, shape=(1,))
    cem = CEM.from_settings(space, samples=100, seed=0)
    assert cem.num_elites == 10  # the shared default elite fraction, 0.1
    mppi = MPPI.from_settings(space, samples=16, temperature=0.5, seed=0)
    assert mppi.temperature == 0.5
    with pytest.raises(TypeError, match="abstract"):
        Planner([-1.0], [1.0])  # a planner must say how it plans


def test_proposals_costs_and_defaults_the_base_py_survivors_left_untested():
    """The base.py mutants that outlived the first round of tests (docs/testing.md)."""
    import math

    from mbplan.planners import Planner

    two = MPPI([-1.0, -1.0], [1.0, 1.0], 8, seed=0)
    flat = lambda a: a.sum(dim=(1, 2))  # noqa: E731
    # every wrong proposal shape is refused, whichever side of the right one it falls
    for shape in [(2, 2, 2), (2, 4, 2), (2, 3, 1), (2, 3, 3), (0, 3, 2), (1, 2, 3, 2)]:
        with pytest.raises(ValueError, match=r"proposals must have shape \(M >= 1, H=3, nu=2\)"):
            two.plan(flat, horizon=3, proposals=torch.zeros(shape))
    one = two.plan(flat, horizon=3, proposals=torch.full((1, 3, 2), -1.0))  # one proposal is enough
    assert one.cost == pytest.approx(-6.0)  # and the best candidate here, so it wins

    # costs of any shape but (N,) are refused: fewer, a scalar, an extra axis
    for wrong in (lambda a: flat(a)[:-1], lambda a: flat(a).sum(), lambda a: flat(a)[:, None]):
        with pytest.raises(PlanningError, match=r"objective returned costs of shape"):
            two.plan(wrong, horizon=3)

    # an iteration's mean cost is the mean of its valid costs, inf when none is valid
    inf = math.inf
    stats = Planner.stats(torch.tensor([1.0, inf, 3.0]), 1.0, torch.ones(2))
    assert stats.mean_cost == pytest.approx(2.0) and stats.num_invalid == 1
    assert Planner.stats(torch.tensor([inf, inf]), inf, torch.ones(2)).mean_cost == inf

    # defaults: the warm start is not kept unless asked; MPPI's lambda is 1 from settings
    space = gym.spaces.Box(-1.0, 1.0, shape=(1,))
    assert not CEM([-1.0], [1.0], 4).keep_nominal
    assert not CEM.from_settings(space, samples=4).keep_nominal
    assert MPPI.from_settings(space, samples=4).temperature == 1.0
    target = torch.full((4, 1), 0.9)
    res = CEM([-1.0], [1.0], 4, iterations=1, seed=0).plan(
        quadratic_objective(target), warm_start=target.clone()
    )
    assert not res.kept_nominal and not torch.equal(res.actions, target)


def test_the_last_base_py_survivors_bounds_warm_starts_ties_and_defaults():
    """The base.py mutants the finished mutation run still let live (docs/testing.md)."""
    flat = lambda a: a.sum(dim=(1, 2))  # noqa: E731
    # per-dimension bounds where only one side differs, or where the first dimension is
    # the lowest or the highest: each keeps its own bounds (the scalar fast path would
    # clamp every dimension to the first one's)
    for low, high in [
        ([-1.0, -1.0], [1.0, 0.2]),
        ([-1.0, -1.0], [0.2, 1.0]),
        ([0.0, -1.0], [1.0, 1.0]),
        ([-1.0, 0.0], [1.0, 1.0]),
    ]:
        # MPPI's Gaussian samples are clipped into the bounds (random shooting draws inside them)
        planner = MPPI(low, high, 512, noise_std=2.0, seed=0)
        seen = planner.plan(flat, horizon=2, return_samples=True).samples[0]
        for d in range(2):
            assert seen[..., d].min() >= low[d] and seen[..., d].max() <= high[d]
            assert seen[..., d].min() < low[d] + 0.1 and seen[..., d].max() > high[d] - 0.1
    # a Box of no axis is refused like a 2-D one: the plan's (1,) action would not fit it
    with pytest.raises(ValueError, match="only 1-D Box"):
        CEM.from_space(gym.spaces.Box(-1.0, 1.0, shape=()))
    # a warm start with a third axis, a too-wide one, or one longer than the horizon asked
    two = MPPI([-1.0, -1.0], [1.0, 1.0], 8, seed=0)
    with pytest.raises(ValueError, match=r"warm_start must have shape \(H, nu=2\)"):
        two.plan(flat, warm_start=torch.zeros(3, 2, 2))
    with pytest.raises(ValueError, match=r"warm_start must have shape \(H, nu=2\)"):
        two.plan(flat, warm_start=torch.zeros(3, 3))
    with pytest.raises(ValueError, match="warm_start has 5 steps but horizon=3"):
        two.plan(flat, warm_start=torch.zeros(5, 2), horizon=3)
    # proposals with the right horizon and width but an axis too many, or no batch axis
    for shape in [(1, 3, 2, 2), (2, 3)]:
        with pytest.raises(ValueError, match=r"proposals must have shape \(M >= 1, H=3, nu=2\)"):
            two.plan(flat, horizon=3, proposals=torch.zeros(shape))
    # sizes past CPython's cached small ints: a horizon, a width and a warm start of 300
    wide = CEM([-1.0] * 300, [1.0] * 300, 8, iterations=1, seed=0)
    assert wide.plan(flat, warm_start=torch.zeros(300, 300), horizon=300).actions.shape == (300, 300)
    assert wide.plan(flat, horizon=300, proposals=torch.zeros(1, 300, 300)).actions.shape == (300, 300)
    # the statistics count a NaN cost as invalid too, as their comment says
    from mbplan.planners import Planner

    assert Planner.stats(torch.tensor([1.0, float("nan"), 3.0]), 1.0, torch.ones(2)).num_invalid == 1
    # samples are kept only when asked
    res = two.plan(flat, horizon=3)
    assert res.samples is None and res.sample_costs is None
    # keep-nominal keeps the warm start only when it costs strictly less: on a tie the new plan stays
    planner = CEM([-1.0], [1.0], 8, iterations=1, seed=0, keep_nominal=True)
    warm = torch.full((3, 1), 0.5)
    tie = planner.plan(lambda a: torch.zeros(a.shape[0]), warm_start=warm)
    assert not tie.kept_nominal and not torch.equal(tie.actions, warm)
    # random shooting takes no shared settings (the base class's own_settings, a classmethod)
    rs = RandomShooting.from_settings(gym.spaces.Box(-1.0, 1.0, shape=(1,)), samples=4, iterations=3)
    assert isinstance(rs, RandomShooting) and rs.num_samples == 4


def test_random_shooting_py_survivors_share_spread_defaults_and_discrete_law():
    """The random_shooting.py mutants the mutation session let live (docs/testing.md)."""
    target = torch.full((2, 1), 0.25)
    objective = quadratic_objective(target)
    # the proposals' share is 1 when a proposal is the best candidate, 0 when a sample is
    rs = RandomShooting([-1.0], [1.0], num_samples=10, seed=0)
    assert rs.plan(objective, horizon=2, proposals=target.unsqueeze(0)).proposal_share == 1.0
    res = rs.plan(objective, horizon=2, proposals=torch.full((1, 2, 1), -1.0), return_samples=True)
    assert 0 < int(torch.argmin(res.sample_costs[0])) < 10 and res.proposal_share == 0.0
    assert rs.plan(objective, horizon=2).proposal_share is None
    # uniform sampling reports the uniform law's std, span / sqrt(12), per step and dimension
    wide = RandomShooting([-1.0, 0.0], [1.0, 3.0], num_samples=10, seed=0).plan(
        lambda a: a.sum(dim=(1, 2)), horizon=3
    )
    assert torch.allclose(wide.std, torch.tensor([2.0, 3.0]).expand(3, 2) / 12**0.5)
    # every discrete value is equally likely, the top one too
    d = RandomShooting([0], [2], num_samples=30000, discrete=True, seed=0)
    seen = d.plan(lambda a: a.sum(dim=(1, 2)), horizon=1, return_samples=True).samples[0].flatten()
    for v in (0.0, 1.0, 2.0):
        assert (seen == v).float().mean().item() == pytest.approx(1 / 3, abs=0.01)
    # a sampling name built at run time (as from a command line), not an interned literal
    name = "".join(["gauss", "ian"])
    g = RandomShooting([-1.0], [1.0], num_samples=200, sampling=name, noise_std=0.01, seed=0)
    near = g.plan(objective, warm_start=torch.full((2, 1), 0.5), return_samples=True).samples[0]
    assert (near - 0.5).abs().max().item() < 0.1
    # the defaults and the smallest population
    assert RandomShooting([-1.0], [1.0]).num_samples == 1000
    with pytest.raises(ValueError, match="num_samples"):
        RandomShooting([-1.0], [1.0], num_samples=0)
    # one sample is a population; a run-time "gaussian" is refused for discrete actions too
    assert RandomShooting([-1.0], [1.0], num_samples=1, seed=0).plan(objective, horizon=2).actions.shape == (
        2,
        1,
    )
    with pytest.raises(ValueError, match="gaussian"):
        RandomShooting([0], [2], discrete=True, sampling=name)
    # the second of two proposals wins, past CPython's cached small ints (300 samples)
    many = RandomShooting([-1.0], [1.0], num_samples=300, seed=0)
    two = torch.stack([torch.full((2, 1), -1.0), target])
    assert many.plan(objective, horizon=2, proposals=two).proposal_share == 1.0
    # and at 10 samples, where 12 ^ 2 is not 12 - 2
    assert rs.plan(objective, horizon=2, proposals=two).proposal_share == 1.0
    # gaussian sampling's default std is a quarter of the range (0.5 on [-1, 1], clipped
    # at 2 sigma: the clipped law's std is 0.959 sigma = 0.480)
    spread = RandomShooting([-1.0], [1.0], num_samples=4000, sampling="gaussian", seed=0)
    drawn = spread.plan(objective, horizon=2, return_samples=True).samples[0]
    assert drawn.std().item() == pytest.approx(0.480, abs=0.01)


def test_the_quick_checks_of_a_plan_give_what_isfinite_gave():
    from mbplan.planners import Planner
    from mbplan.types import all_finite

    nan, inf = float("nan"), math.inf
    cases = [
        torch.tensor([]),
        torch.tensor([1.0, -2.0]),
        torch.tensor([1.0, nan]),
        torch.tensor([-inf, 0.0]),
        torch.tensor([3e38, -3e38]),  # finite, near the largest float32
        torch.tensor([[1.0, 2.0], [inf, 3.0]], dtype=torch.float64),
        torch.tensor([nan], dtype=torch.float16),
        torch.tensor([1.0], dtype=torch.bfloat16),
        torch.tensor([1, 2]),
        torch.tensor([True]),
        torch.tensor([3e38 + 3e38j]),  # finite parts, |z| past float32
        torch.tensor([1.0 + 1j, complex(0.0, inf)]),
    ]
    for t in cases:
        assert all_finite(t) == bool(torch.isfinite(t).all()), t

    # an objective's -inf is as invalid as NaN and +inf: ranked last, counted, never the plan
    def objective(actions):
        c = actions.sum(dim=(1, 2))
        c[actions[:, 0, 0] < 0] = -inf  # would win every argmin if it counted
        return c

    for cls in ALL:
        res = cls([-1.0], [1.0], num_samples=64, seed=0).plan(objective, horizon=2)
        assert res.iterations[0].num_invalid > 5 and float(res.actions[0, 0]) >= 0.0
    # the first state of a batch whose candidates are all invalid is named
    with pytest.raises(PlanningError, match="state 1 of the batch"):
        MPPI([-1.0], [1.0], 8, seed=0).plan_batch(
            lambda a: torch.where(torch.arange(3)[:, None] >= 1, nan, a.sum(dim=(2, 3))), horizon=2, batch=3
        )
    # costs whose sum overflows are all valid, their mean inf (as the plain mean gives)
    big = Planner.stats(torch.tensor([1.5e308, 1.5e308], dtype=torch.float64), 1.0, torch.ones(2))
    assert big.num_invalid == 0 and big.mean_cost == inf and big.best_cost == 1.5e308
    # the rows of a batch are counted one by one: a valid row, one with an inf, one of NaN
    rows = torch.tensor([[1.0, 3.0], [inf, 4.0], [nan, nan]])
    got = Planner.batch_stats(rows, torch.zeros(3), torch.ones(2))
    assert [s.num_invalid for s in got] == [0, 1, 2]
    assert [s.mean_cost for s in got] == [2.0, 4.0, inf]
    for rows, invalid, means in (
        (torch.tensor([[1.0, 3.0, 5.0], [inf, 4.0, 4.0]]), [0, 1], [3.0, 4.0]),  # an inf row alone
        (torch.tensor([[1.0, 3.0, 5.0], [nan, 2.0, 2.0]]), [0, 1], [3.0, 2.0]),  # a NaN row alone
    ):
        got = Planner.batch_stats(rows, torch.zeros(2), torch.ones(2))
        assert [s.num_invalid for s in got] == invalid and [s.mean_cost for s in got] == means
    # a std of NaN, of inf, of 0, or one rounded to 0 in the planner's dtype is refused
    at_zero = quadratic_objective(torch.zeros(2, 2))
    for bad in (nan, inf, 0.0, 1e-50, [0.5, -1.0], [0.5, nan]):
        with pytest.raises(ValueError, match="std must be positive and finite"):
            MPPI([-1.0, -1.0], [1.0, 1.0], 8, noise_std=bad, seed=0).plan(at_zero, horizon=2)
    tiny = MPPI([-1.0, -1.0], [1.0, 1.0], 8, noise_std=[0.5, 1e-30], seed=0).plan(at_zero, horizon=2)
    assert tiny.std[0].tolist() == pytest.approx([0.5, 1e-30], rel=1e-6)  # small but positive: kept


def test_in_dtype_is_the_tensor_itself_in_its_dtype_and_to_in_another():
    from mbplan.types import in_dtype

    t = torch.arange(6, dtype=torch.float32).reshape(2, 3)
    assert in_dtype(t, torch.float32) is t  # no copy, no new view
    for dtype in (torch.float64, torch.bfloat16, torch.int64):
        got = in_dtype(t, dtype)
        assert got.dtype == dtype and torch.equal(got, t.to(dtype))
