import pytest
import torch

from mbplan import MPPI, mppi_weights
from tests.conftest import quadratic_objective


def test_weights_are_a_softmax_of_negative_cost():
    costs = torch.tensor([3.0, 1.0, 2.0, float("inf")])
    w = mppi_weights(costs, temperature=0.5)
    expected = torch.exp(-torch.tensor([2.0, 0.0, 1.0]) / 0.5)
    expected = expected / expected.sum()
    assert torch.allclose(w[:3], expected)
    assert w[3] == 0
    assert w.sum().item() == pytest.approx(1.0)
    for bad in (0.0, -0.5):
        with pytest.raises(ValueError, match="temperature"):
            mppi_weights(costs, bad)


def _one_shot(temperature):
    planner = MPPI([-1.0], [1.0], num_samples=200, noise_std=0.5, temperature=temperature, seed=7)
    res = planner.plan(quadratic_objective(torch.full((4, 1), 0.6)), horizon=4, return_samples=True)
    samples, costs = res.samples[0], res.sample_costs[0]
    return res, samples, costs


def test_low_temperature_gives_the_best_sample():
    res, samples, costs = _one_shot(1e-6)
    best = samples[torch.argmin(costs)]
    assert torch.allclose(res.actions, best, atol=1e-6)
    assert res.iterations[0].ess == pytest.approx(1.0, abs=1e-3)


def test_high_temperature_gives_the_plain_mean():
    res, samples, _ = _one_shot(1e8)
    assert torch.allclose(res.actions, samples.mean(dim=0), atol=1e-5)
    assert res.iterations[0].ess == pytest.approx(200, rel=1e-3)


def test_weighted_mean_pulls_toward_cheap_plans():
    # The lecture's picture: samples spread around 0, optimum at 3; the weighted mean
    # lands near the optimum while the plain mean stays near 0.
    target = torch.full((1, 1), 3.0)
    planner = MPPI([-6.0], [6.0], num_samples=500, noise_std=2.0, temperature=0.5, seed=0)
    res = planner.plan(quadratic_objective(target), horizon=1, return_samples=True)
    assert 2.0 < res.actions.item() < 3.5
    assert abs(res.samples[0].mean().item()) < 0.5


def test_iterations_converge_and_stay_in_bounds():
    target = torch.tensor([[0.2], [1.5], [-0.4]])  # 1.5 is out of bounds -> clipped to 1
    planner = MPPI([-1.0], [1.0], num_samples=500, noise_std=0.3, temperature=0.05, iterations=6, seed=0)
    res = planner.plan(quadratic_objective(target), horizon=3)
    assert torch.allclose(res.actions, torch.tensor([[0.2], [1.0], [-0.4]]), atol=0.08)
    assert (res.actions.abs() <= 1).all()


def test_control_cost_term_shifts_the_weights():
    def run(gamma):
        p = MPPI(
            [-2.0], [2.0], num_samples=300, noise_std=0.5, temperature=1.0, control_cost_weight=gamma, seed=2
        )
        warm = torch.full((3, 1), 1.0)
        return p.plan(lambda a: torch.zeros(a.shape[0]), warm_start=warm).actions

    # With a flat objective only the control cost ranks samples: it favours noise
    # opposing the mean, pulling the plan back toward zero.
    assert run(1.0).mean() < run(0.0).mean() - 0.2


def test_seeded_determinism():
    def run(seed):
        return (
            MPPI([-1.0], [1.0], num_samples=64, seed=seed)
            .plan(quadratic_objective(torch.zeros(5, 1)), horizon=5)
            .actions
        )

    assert torch.equal(run(0), run(0))
    assert not torch.equal(run(0), run(1))


def test_the_update_is_the_weighted_mean_and_its_figures_are_the_weights_own():
    """The mutation run of mppi.py: the reported elite cost, ESS and mean must be the
    weights' own (a weighted mean cost written ``w - c`` or ``1 // sum`` survived)."""
    warm = torch.full((5, 2), 0.2)
    planner = MPPI([-1.0, -1.0], [1.0, 1.0], num_samples=64, noise_std=0.4, temperature=0.3, seed=3)
    res = planner.plan(quadratic_objective(torch.full((5, 2), 0.5)), warm, return_samples=True)
    samples, costs = res.samples[0], res.sample_costs[0]
    w = mppi_weights(costs, 0.3)
    assert torch.allclose(res.mean, torch.einsum("n,nhd->hd", w, samples), atol=1e-6)
    it = res.iterations[0]
    assert it.elite_cost == pytest.approx(float((w * costs).sum()), rel=1e-5)
    assert it.ess == pytest.approx(float(1.0 / (w**2).sum()), rel=1e-5)
    assert 1.0 < it.ess < 64.0  # neither one sample nor all: the check above can tell them apart


def test_the_control_cost_term_is_williams_gamma_lambda_mu_sigma_inverse_eps():
    """``gamma * lambda * sum_t mu_t^T Sigma^-1 eps_t`` (Williams et al. 2017, eq. 8) with a
    non-zero mean: at mean 0 the term vanishes, which is how its mutants survived."""
    warm = torch.tensor([[0.3, -0.2], [0.1, 0.4], [-0.5, 0.2]])
    std, lam, gamma = torch.tensor([0.4, 0.8]), 0.5, 0.7
    planner = MPPI([-1.0, -1.0], [1.0, 1.0], num_samples=128, noise_std=std, temperature=lam,
                   control_cost_weight=gamma, seed=5)  # fmt: skip
    res = planner.plan(quadratic_objective(torch.zeros(3, 2)), warm, return_samples=True)
    samples, costs = res.samples[0], res.sample_costs[0]
    eps = samples - warm  # the in-bound perturbations (N, H, nu)
    quad = (eps * (warm / std**2)).sum(dim=(1, 2))
    w = mppi_weights(costs + gamma * lam * quad, lam)
    assert torch.allclose(res.mean, torch.einsum("n,nhd->hd", w, samples), atol=1e-6)
    plain = mppi_weights(costs, lam)
    assert not torch.allclose(torch.einsum("n,nhd->hd", plain, samples), res.mean, atol=1e-3)


def test_add_mean_scores_the_current_mean_as_a_candidate():
    warm = torch.full((4, 1), 0.25)
    for add in (True, False):
        planner = MPPI([-1.0], [1.0], num_samples=32, noise_std=0.5, add_mean=add, seed=1)
        res = planner.plan(quadratic_objective(warm), warm, return_samples=True)
        has_mean = any(torch.equal(s, warm) for s in res.samples[0])
        assert has_mean == add
        if add:  # the objective's minimum is the mean itself, so it is the best candidate
            assert res.iterations[0].best_cost == 0.0


def test_proposal_share_is_the_weight_of_the_proposals_only():
    target = torch.full((4, 1), 0.5)
    good, bad = target.unsqueeze(0), -target.unsqueeze(0)
    planner = MPPI([-1.0], [1.0], num_samples=50, noise_std=0.3, temperature=0.01, seed=2)
    objective = quadratic_objective(target)
    assert planner.plan(objective, horizon=4, proposals=good).proposal_share > 0.99
    assert planner.plan(objective, horizon=4, proposals=bad).proposal_share < 1e-6
    assert planner.plan(objective, horizon=4).proposal_share is None
    # at a high temperature every candidate weighs alike: the share is the proposals' m of N + m
    warm = planner.plan(objective, horizon=4)
    flat = MPPI([-1.0], [1.0], num_samples=50, noise_std=0.3, temperature=1e6, seed=2)
    res = flat.plan(objective, warm.mean, proposals=torch.cat([good, bad]), return_samples=True)
    w = mppi_weights(res.sample_costs[0], 1e6)
    assert res.proposal_share == pytest.approx(float(w[-2:].sum()), rel=1e-6)
    assert res.proposal_share == pytest.approx(2 / 52, rel=1e-3)


def test_settings_and_refusals():
    import gymnasium as gym

    space = gym.spaces.Box(-1.0, 1.0, (1,))
    built = MPPI.from_settings(space, samples=16, iterations=None, temperature=0.5)
    assert built.iterations == 1 and built.num_samples == 16 and built.temperature == 0.5
    default = MPPI([-1.0], [3.0])
    assert default.num_samples == 1000 and default.temperature == 1.0 and default.add_mean is False
    # noise_std None: a quarter of the action range
    assert torch.allclose(default.plan(lambda a: a.sum(dim=(1, 2)), horizon=3).std, torch.full((3, 1), 1.0))
    assert MPPI([-1.0], [1.0], num_samples=1).num_samples == 1
    for bad, match in (
        (dict(num_samples=0), "num_samples"),
        (dict(temperature=0.0), "temperature"),
        (dict(temperature=-1.0), "temperature"),
        (dict(iterations=0), "iterations"),
        (dict(control_cost_weight=-0.1), "control_cost_weight"),
    ):
        with pytest.raises(ValueError, match=match):
            MPPI([-1.0], [1.0], **bad)


def test_the_weights_subtract_the_least_cost_before_dividing_by_lambda():
    """``(C - min C) / lambda``: large costs whose differences are small keep their weights,
    where ``(C + min C) / lambda`` would round the differences away in float32."""
    base = torch.tensor([0.0, 1.0, 2.0, 4.0])
    w = mppi_weights(1e6 + base, 0.3)
    assert torch.allclose(w, torch.softmax(-base / 0.3, dim=0), rtol=1e-5, atol=0)
