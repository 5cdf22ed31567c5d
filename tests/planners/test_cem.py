import math

import pytest
import torch

from mbplan import CEM, ICEM, cem_refit
from mbplan.planners import colored_noise
from tests.conftest import quadratic_objective


def test_pencil_example_from_the_lecture():
    # Samples (-1, 0.5, 1.5, 2.5, 3.5, 4.5) on C(u) = (u - 3)^2 with K = 3 elites:
    # elites 2.5, 3.5, 1.5 (ties broken by order) -> mean 2.5, population variance 2/3.
    u = torch.tensor([-1.0, 0.5, 1.5, 2.5, 3.5, 4.5], dtype=torch.float64).unsqueeze(1)
    costs = (u[:, 0] - 3.0) ** 2
    mean, var = cem_refit(u, costs, num_elites=3)
    assert mean.item() == pytest.approx(2.5)
    assert var.item() == pytest.approx(2.0 / 3.0)
    # The mean moved toward the optimum and the variance shrank from 4.
    assert abs(mean.item() - 3.0) < abs(0.0 - 3.0)
    assert var.item() < 4.0


def test_pencil_example_through_the_planner():
    # One CEM iteration with alpha = 0 whose "random" samples are the pencil numbers.
    planner = CEM([-10.0], [10.0], num_samples=6, num_elites=3, iterations=1, alpha=0.0, init_std=2.0)
    samples = torch.tensor([-1.0, 0.5, 1.5, 2.5, 3.5, 4.5])
    planner.randn = lambda *shape: samples.reshape(1, 6, 1) / 2.0  # mean 0 + 2 * z
    import mbplan.planners.cem as cem_mod

    original = cem_mod.colored_noise
    cem_mod.colored_noise = lambda beta, h, n, nu, **kw: samples.reshape(1, 6, 1) / 2.0
    try:
        res = planner.plan(lambda a: (a[:, 0, 0] - 3.0) ** 2, horizon=1)
    finally:
        cem_mod.colored_noise = original
    assert res.mean.item() == pytest.approx(2.5)
    assert res.std.item() ** 2 == pytest.approx(2.0 / 3.0, rel=1e-5)
    assert res.cost == pytest.approx(0.25)


def test_refit_rejects_bad_arguments():
    with pytest.raises(ValueError, match="num_elites"):
        cem_refit(torch.zeros(4, 2), torch.zeros(4), 5)
    with pytest.raises(ValueError, match="costs must have shape"):
        cem_refit(torch.zeros(4, 2), torch.zeros(3), 2)


RAMP = torch.stack([torch.linspace(-0.6, 0.6, 6), torch.linspace(0.8, 0.2, 6)], dim=1)  # (6, 2)


def test_cem_converges_on_quadratic_and_stays_in_bounds():
    planner = CEM([-1.0, -1.0], [1.0, 1.0], num_samples=400, iterations=8, seed=0)
    res = planner.plan(quadratic_objective(RAMP), horizon=6)
    assert res.actions.shape == (6, 2)
    assert torch.allclose(res.actions, RAMP, atol=0.05)
    assert (res.actions >= -1).all() and (res.actions <= 1).all()
    assert len(res.iterations) == 8
    assert res.iterations[-1].std < 0.2 * res.iterations[0].std


def test_icem_reduces_cost_twentyfold_with_fewer_samples():
    start_cost = quadratic_objective(RAMP)(torch.zeros(1, 6, 2)).item()
    planner = ICEM([-1.0, -1.0], [1.0, 1.0], num_samples=400, iterations=8, seed=0)
    res = planner.plan(quadratic_objective(RAMP), horizon=6)
    assert res.cost < start_cost / 20
    assert sum(it.num_samples for it in res.iterations) < 8 * 400 * 0.6


def test_elite_fraction_controls_tightening():
    target = torch.zeros(5, 1)
    stds = {}
    for frac in (0.05, 0.5):
        planner = CEM([-2.0], [2.0], num_samples=200, elite_fraction=frac, iterations=3, alpha=0.0, seed=1)
        stds[frac] = planner.plan(quadratic_objective(target), horizon=5).iterations[-1].std
    assert stds[0.05] < 0.5 * stds[0.5]


def test_std_floor_and_return_best():
    planner = CEM([-1.0], [1.0], num_samples=50, iterations=20, min_std=0.05, return_best=True, seed=0)
    res = planner.plan(quadratic_objective(torch.zeros(3, 1)), horizon=3)
    assert (res.std >= 0.05 - 1e-7).all()
    # return_best gives an evaluated sample whose cost is the reported one.
    assert quadratic_objective(torch.zeros(3, 1))(res.actions.unsqueeze(0)).item() == pytest.approx(res.cost)


def test_seeded_determinism():
    def run(seed):
        return ICEM([-1.0], [1.0], num_samples=64, seed=seed).plan(
            quadratic_objective(torch.full((6, 1), 0.4)), horizon=6
        )

    a, b, c = run(3), run(3), run(4)
    assert torch.equal(a.actions, b.actions)
    assert not torch.equal(a.actions, c.actions)


def test_icem_population_decay_keeps_elites_and_adds_mean():
    planner = ICEM([-1.0], [1.0], num_samples=100, num_elites=10, iterations=3, population_decay=2.0, seed=0)
    assert [planner.population(i) for i in range(3)] == [100, 50, 25]
    res = planner.plan(quadratic_objective(torch.zeros(4, 1)), horizon=4, return_samples=True)
    assert res.samples is not None
    sizes = [s.shape[0] for s in res.samples]
    # 30% of 10 elites = 3 kept from iteration 1 on, plus the mean in the last one.
    assert sizes == [100, 50 + 3, 25 + 3 + 1]
    # Kept elites are shifted to the next plan call.
    kept = planner._kept.clone()
    planner.advance(1)
    assert torch.equal(planner._kept[:-1], kept[1:])
    planner.reset()
    assert planner._kept is None


def test_colored_noise_unit_variance_and_smoothness():
    g = torch.Generator().manual_seed(0)
    white = colored_noise(0.0, 32, 4000, 1, generator=g)
    red = colored_noise(3.0, 32, 4000, 1, generator=g)
    odd = colored_noise(2.0, 31, 4000, 2, generator=g)
    for x in (white, red, odd):
        assert x.var().item() == pytest.approx(1.0, rel=0.05)

    # Higher beta: neighbouring steps are strongly correlated.
    def lag1(x):
        return torch.corrcoef(torch.stack([x[:-1].flatten(), x[1:].flatten()]))[0, 1].item()

    assert abs(lag1(white)) < 0.05
    assert lag1(red) > 0.8


def test_constructor_errors_name_the_problem():
    with pytest.raises(ValueError, match="elite_fraction"):
        CEM([-1.0], [1.0], elite_fraction=0.0)
    with pytest.raises(ValueError, match="alpha"):
        CEM([-1.0], [1.0], alpha=1.0)
    with pytest.raises(ValueError, match="population_decay"):
        CEM([-1.0], [1.0], population_decay=0.5)
    with pytest.raises(ValueError, match="continuous"):
        CEM([0], [3], discrete=True)
    assert math.isfinite(CEM([-1.0], [1.0]).num_elites)


def test_refit_and_population_edges_the_mutation_run_of_cem_py_found_untested():
    # the population variance of the K cheapest, with deviations beyond 1 and of both signs
    samples = torch.tensor([[0.0], [1.0], [5.0], [9.0]])
    mean, var = cem_refit(samples, torch.tensor([0.0, 1.0, 2.0, 3.0]), 3)
    assert mean.item() == pytest.approx(2.0) and var.item() == pytest.approx(14 / 3)
    # iCEM's decaying population never falls below twice the elites, nor rises above N
    cem = CEM([-1.0], [1.0], num_samples=100, num_elites=10, iterations=3, population_decay=10.0)
    assert [cem.population(i) for i in range(3)] == [100, 20, 20]
    assert CEM([-1.0], [1.0], num_samples=10, num_elites=5, population_decay=1.5).population(1) == 10
    # the edges the constructor accepts
    assert CEM([-1.0], [1.0], num_samples=2).num_samples == 2
    assert CEM([-1.0], [1.0], num_samples=8, elite_fraction=1.0).num_elites == 8
    assert CEM([-1.0], [1.0], num_samples=8, num_elites=8).num_elites == 8
    assert CEM([-1.0], [1.0], min_std=0.0).min_std == 0.0
    with pytest.raises(ValueError, match="num_elites"):
        CEM([-1.0], [1.0], num_samples=8, num_elites=9)


def test_the_proposals_share_counts_the_elites_kept_from_them():
    """A proposal at the optimum wins every iteration, and the copies of it kept as elites
    (iCEM's kept elites) count as the proposals' too: 1, 2, 3 of the 4 elites after 1, 2,
    3 iterations. A miscounted origin of the kept elites (cosmic-ray's slice mutants of
    cem.py) gives 1 of 4 every time."""
    target = torch.full((3, 1), 0.3)
    shares = []
    for iterations in (1, 2, 3):
        planner = CEM([-1.0], [1.0], num_samples=16, num_elites=4, keep_elite_fraction=1.0,
                      iterations=iterations, init_std=0.8, seed=0)  # fmt: skip
        res = planner.plan(quadratic_objective(target), horizon=3, proposals=target.unsqueeze(0))
        shares.append(res.proposal_share)
    assert shares == [0.25, 0.5, 0.75]


def squares(actions: torch.Tensor) -> torch.Tensor:
    """``sum_t ||u_t||^2`` for actions ``(N, H, nu)`` of any horizon."""
    return (actions**2).sum(dim=(1, 2))


def test_cem_py_survivors_noise_spectrum_kept_elites_best_and_defaults():
    """The cem.py mutants the first fresh mutation session let live (docs/testing.md)."""
    # the refit takes K anywhere in [1, N] and nothing outside
    samples, costs = torch.arange(4.0).unsqueeze(1), torch.arange(4.0)
    assert cem_refit(samples, costs, 1)[0].item() == 0.0
    assert cem_refit(samples, costs, 4)[0].item() == pytest.approx(1.5)
    for bad in (0, 5):
        with pytest.raises(ValueError, match="num_elites"):
            cem_refit(samples, costs, bad)

    # white noise is the generator's own normal stream; any beta > 0 is coloured
    g = torch.Generator().manual_seed(3)
    white = colored_noise(0.0, 6, 5, 2, generator=g)
    assert torch.equal(white, torch.randn(6, 5, 2, generator=torch.Generator().manual_seed(3)))
    # unit variance at every length, even and odd (the Nyquist bin is real for even H),
    # and for a shallow spectrum, where each bin's share of the power is large
    for beta in (0.5, 1.0, 2.5):
        for h in (2, 3, 4, 5, 8, 9):
            x = colored_noise(beta, h, 40000, 1, generator=torch.Generator().manual_seed(h))
            assert x.var().item() == pytest.approx(1.0, rel=0.03), (beta, h)
    # the power falls as 1 / f^beta: the periodogram's log-log slope over the interior bins
    for beta in (1.0, 2.5):
        x = colored_noise(beta, 64, 4000, 1, generator=torch.Generator().manual_seed(1))
        power = (torch.fft.rfft(x[:, :, 0].double(), dim=0).abs() ** 2).mean(dim=1)[1:-1]
        f = torch.fft.rfftfreq(64, dtype=torch.float64)[1:-1]
        design = torch.stack([f.log(), torch.ones_like(f)], 1)
        slope = torch.linalg.lstsq(design, power.log().unsqueeze(1)).solution
        assert slope[0].item() == pytest.approx(-beta, abs=0.1), beta

    # the constructor's edges: one sample, no iterations, keep fractions and alphas outside
    for kwargs, name in [
        (dict(num_samples=1), "num_samples"),
        (dict(iterations=0), "iterations"),
        (dict(keep_elite_fraction=-0.5), "keep_elite_fraction"),
        (dict(keep_elite_fraction=1.5), "keep_elite_fraction"),
        (dict(alpha=1.5), "alpha"),
    ]:
        with pytest.raises(ValueError, match=name):
            CEM([-1.0], [1.0], **kwargs)
    # the defaults: CEM's (PETS's) and iCEM's (Pinneri et al. 2020)
    cem = CEM([-1.0], [1.0])
    assert (cem.num_samples, cem.iterations, cem.noise_beta, cem.keep_elite_fraction) == (500, 5, 0.0, 0.0)
    icem = ICEM([-1.0], [1.0])
    assert (icem.num_samples, icem.iterations, icem.noise_beta, icem.population_decay) == (300, 4, 2.5, 1.25)
    assert icem.keep_elite_fraction == 0.3 and icem.add_mean and icem.return_best

    # advance with no kept elites, or by no step, changes nothing
    fresh = ICEM([-1.0], [1.0], num_samples=20, seed=0)
    fresh.advance(1)
    assert fresh._kept is None
    fresh.plan(squares, horizon=5)
    kept = fresh._kept.clone()
    fresh.advance(0)
    fresh.advance(-1)
    assert torch.equal(fresh._kept, kept)
    # the kept elites enter the next plan of the same horizon (one elite kept: 0.3 of 3),
    # shifted; a plan of another horizon starts without them
    one = CEM([-1.0], [1.0], num_samples=12, num_elites=3, keep_elite_fraction=0.3, iterations=1, seed=0)
    one.plan(squares, horizon=5)
    assert one._kept.shape == (5, 1, 1)
    one.advance(1)
    carried = one._kept[:, 0]
    first = one.plan(squares, horizon=5, return_samples=True).samples[0]
    assert first.shape[0] == 13 and torch.equal(first[12], carried)
    assert one.plan(squares, horizon=3, return_samples=True).samples[0].shape[0] == 12
    assert one.plan(squares, horizon=8).actions.shape == (8, 1)
    # the mean is a candidate of the last iteration, whatever the number of iterations
    four = CEM([-1.0], [1.0], num_samples=10, num_elites=2, iterations=4, add_mean=True, seed=0)
    sizes = [s.shape[0] for s in four.plan(squares, horizon=5, return_samples=True).samples]
    assert sizes == [10, 10, 10, 11]

    # the best sequence seen is returned, not the last iteration's best: an objective
    # whose costs rise with every call
    calls = []

    def rising(a):
        calls.append(a.clone())
        return quadratic_objective(torch.zeros(5, 1))(a) + 100.0 * len(calls)

    res = CEM([-1.0], [1.0], num_samples=16, iterations=3, return_best=True, seed=0).plan(rising, horizon=5)
    first_costs = quadratic_objective(torch.zeros(5, 1))(calls[0]) + 100.0
    assert res.cost == pytest.approx(first_costs.min().item())
    assert torch.equal(res.actions, calls[0][int(first_costs.argmin())])
    # on a tie the first best stays
    calls.clear()
    tie = CEM([-1.0], [1.0], num_samples=16, iterations=3, return_best=True, seed=0).plan(
        lambda a: (calls.append(a.clone()), torch.zeros(a.shape[0]))[1], horizon=5
    )
    assert torch.equal(tie.actions, calls[0][0])

    # the proposals' share at sizes where a slice written n | k or n ^ k (for n + k), or
    # S ^ m (for S - m), lands elsewhere: 9 samples, 3 elites all kept, one proposal at
    # the optimum; a second plan starts from the first one's kept elites, whose origin
    # it has not recorded (and must not read)
    target = torch.full((3, 1), 0.3)
    shares = []
    for iterations in (1, 2, 3):
        planner = CEM([-1.0], [1.0], num_samples=9, num_elites=3, keep_elite_fraction=1.0,
                      iterations=iterations, init_std=0.8, seed=0)  # fmt: skip
        for _ in range(2):
            res = planner.plan(quadratic_objective(target), horizon=3, proposals=target.unsqueeze(0))
            shares.append(res.proposal_share)
    # first plans: the proposal, then its kept copies too, win 1, 2, 3 of the 3 elites;
    # second plans: copies kept from the first plan come first on the tie (stable sort)
    # and count as samples, so only this plan's proposal (or none) is the proposals'
    assert shares == pytest.approx([1 / 3, 1 / 3, 2 / 3, 1 / 3, 1.0, 0.0])


def test_cem_py_survivors_ties_sizes_and_the_std_smoothing():
    """The rest of cem.py's survivors that a test can tell apart (docs/testing.md)."""
    # the refit refuses costs of any other shape, and breaks ties by sample order
    # (a non-stable sort reorders ties from ~100 candidates on this CPU)
    samples = torch.arange(200.0).unsqueeze(1)
    for wrong in (torch.zeros(201), torch.zeros(200, 1)):
        with pytest.raises(ValueError, match="costs must have shape"):
            cem_refit(samples, wrong, 10)
    assert cem_refit(samples, torch.zeros(200), 10)[0].item() == pytest.approx(4.5)
    # so does the planner: on a flat objective the elites are the first K samples
    cem = CEM([-1.0], [1.0], num_samples=200, num_elites=10, iterations=1, alpha=0.0, seed=0)
    res = cem.plan(lambda a: torch.zeros(a.shape[0]), horizon=2, return_samples=True)
    assert torch.allclose(res.mean, res.samples[0][:10].mean(dim=0))
    # the std is smoothed as alpha * std + (1 - alpha) * elite std
    cem = CEM([-1.0], [1.0], num_samples=50, num_elites=5, iterations=1, alpha=0.5, init_std=0.4, seed=0)
    res = cem.plan(quadratic_objective(torch.zeros(2, 1)), horizon=2, return_samples=True)
    order = torch.argsort(res.sample_costs[0], stable=True)[:5]
    elite_std = res.samples[0][order].std(dim=0, unbiased=False)
    assert torch.allclose(res.std, 0.5 * 0.4 + 0.5 * elite_std)
    # with one step there is no spectrum: the noise is the generator's normal stream
    one = colored_noise(2.5, 1, 5, 2, generator=torch.Generator().manual_seed(4))
    assert torch.equal(one, torch.randn(1, 5, 2, generator=torch.Generator().manual_seed(4)))
    # the constructor's other edges: a negative or too large elite fraction, a negative
    # alpha, no elites; a small fraction still leaves one elite
    for kwargs, name in [
        (dict(elite_fraction=-0.5), "elite_fraction"),
        (dict(elite_fraction=1.5), "elite_fraction"),
        (dict(alpha=-0.5), "alpha"),
        (dict(num_elites=0), "num_elites"),
    ]:
        with pytest.raises(ValueError, match=name):
            CEM([-1.0], [1.0], num_samples=10, **kwargs)
    assert CEM([-1.0], [1.0], num_samples=10, elite_fraction=0.01).num_elites == 1
    # sizes past CPython's cached small ints: kept elites reused at a horizon of 300, the
    # mean added in the 300th iteration
    long = CEM([-1.0], [1.0], num_samples=10, num_elites=2, keep_elite_fraction=1.0, iterations=1, seed=0)
    long.plan(squares, horizon=300)
    assert long.plan(squares, horizon=300, return_samples=True).samples[0].shape[0] == 12
    many = CEM([-1.0], [1.0], num_samples=4, num_elites=1, iterations=300, add_mean=True, seed=0)
    sizes = [s.shape[0] for s in many.plan(squares, horizon=1, return_samples=True).samples]
    assert sizes[-1] == 5 and set(sizes[:-1]) == {4}


def test_cem_py_last_survivors_default_spread_single_kept_elite_and_best_tracking():
    """The cem.py mutants the second round of tests still let live (docs/testing.md)."""
    for kwargs, name in [(dict(min_std=-0.5), "min_std"), (dict(noise_beta=-0.5), "noise_beta")]:
        with pytest.raises(ValueError, match=name):
            CEM([-1.0], [1.0], **kwargs)
    # the default initial std is a quarter of the range: sigma 0.5 on [-1, 1], clipped at
    # 2 sigma, where the clipped law's std is 0.959 sigma = 0.480
    cem = CEM([-1.0], [1.0], num_samples=4000, iterations=1, seed=0)
    first = cem.plan(squares, horizon=2, return_samples=True).samples[0]
    assert first.std().item() == pytest.approx(0.480, abs=0.01)
    # advance() shifts by one step by default
    planner = ICEM([-1.0], [1.0], num_samples=20, seed=0)
    planner.plan(squares, horizon=4)
    kept = planner._kept.clone()
    planner.advance()
    assert torch.equal(planner._kept[:-1], kept[1:])
    # one kept elite (0.3 of 3) still carries its origin: the proposal's kept copy counts
    target = torch.full((3, 1), 0.3)
    shares = []
    for iterations in (1, 2):
        one = CEM([-1.0], [1.0], num_samples=9, num_elites=3, keep_elite_fraction=0.3, iterations=iterations,
                  init_std=0.8, seed=0)  # fmt: skip
        shares.append(
            one.plan(quadratic_objective(target), horizon=3, proposals=target.unsqueeze(0)).proposal_share
        )
    assert shares == pytest.approx([1 / 3, 2 / 3])
    # the best so far is replaced by an iteration whose best beats it, whatever its other
    # elites cost
    calls = []

    def stepped(a):
        calls.append(None)
        return torch.arange(a.shape[0], dtype=a.dtype) - 0.5 * (len(calls) - 1)

    res = CEM([-1.0], [1.0], num_samples=10, num_elites=3, iterations=2, return_best=True, seed=0).plan(
        stepped, horizon=2
    )
    assert res.cost == pytest.approx(-0.5)
