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
    with pytest.raises(ValueError, match="temperature"):
        mppi_weights(costs, 0.0)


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
