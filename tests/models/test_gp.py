"""The Gaussian process and its exact moment matching, against Monte Carlo."""

import numpy as np
import pytest
import torch

from mbplan.models.gp import GaussianProcess, GPError, se_moment_match

N_MC = 200_000


def random_gp(d=3, e=2, n=40, seed=0, **kwargs):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d, generator=g, dtype=torch.float64)
    y = torch.stack([torch.sin(x[:, 0]) + 0.3 * x[:, 1], torch.cos(x[:, 2]) * x[:, 0]], 1)[:, :e]
    y = y + 0.01 * torch.randn(n, e, generator=g, dtype=torch.float64)
    gp = GaussianProcess(seed=seed, **kwargs)
    gp.fit(x, y)
    return gp, x, y


def random_gaussian(d, seed, scale=0.3):
    g = torch.Generator().manual_seed(seed)
    m = 0.3 * torch.randn(d, generator=g, dtype=torch.float64)
    a = scale * torch.randn(d, d, generator=g, dtype=torch.float64)
    return m, a @ a.T + 0.05 * torch.eye(d, dtype=torch.float64)


def mc_moments(gp, m, s, seed=1):
    torch.manual_seed(seed)
    xs = torch.distributions.MultivariateNormal(m, s).sample((N_MC,))
    mu, var = gp.predict(xs)
    mean = mu.mean(0)
    cov = torch.cov(mu.T) + torch.diag(var.mean(0))  # law of total covariance, latent f
    cross = (xs - xs.mean(0)).T @ (mu - mean) / N_MC
    return mean, cov, torch.linalg.solve(s, cross), mu.std(0)


@pytest.mark.parametrize("sparse", [False, True], ids=["full", "fitc"])
@pytest.mark.parametrize("seed", [0, 1])
def test_moment_matching_agrees_with_monte_carlo(sparse, seed):
    kwargs = dict(sparse_threshold=60, num_inducing=30) if sparse else {}
    gp, _, _ = random_gp(n=80 if sparse else 40, seed=seed, **kwargs)
    assert gp.sparse == sparse
    m, s = random_gaussian(3, seed + 10)
    mean, cov, v = gp.moment_match(m, s)
    mc_mean, mc_cov, mc_v, mc_std = mc_moments(gp, m, s)
    # mean within 5 Monte Carlo standard errors (plus a hair)
    assert torch.all((mean - mc_mean).abs() < 5 * mc_std / N_MC**0.5 + 1e-3), (mean, mc_mean)
    # covariance within 2% of the MC variance scale, input-output term within 0.02
    scale = torch.sqrt(torch.outer(torch.diagonal(mc_cov), torch.diagonal(mc_cov)))
    assert torch.all((cov - mc_cov).abs() < 0.02 * scale), (cov, mc_cov)
    assert torch.allclose(v, mc_v, atol=0.02), (v, mc_v)


def test_deterministic_moments_omit_the_posterior_variance():
    gp, _, _ = random_gp()
    m, s = random_gaussian(3, 3)
    _, cov_gp, _ = gp.moment_match(m, s)
    _, cov_det, _ = se_moment_match(gp.support, gp.beta, gp.lengthscales, gp.signal_var, m, s)
    torch.manual_seed(0)
    xs = torch.distributions.MultivariateNormal(m, s).sample((N_MC,))
    mu, var = gp.predict(xs)
    assert torch.allclose(cov_det, torch.cov(mu.T), rtol=0.03, atol=1e-4)
    assert torch.allclose(torch.diagonal(cov_gp - cov_det), var.mean(0), rtol=0.03, atol=1e-6)


def test_a_point_input_gives_the_posterior_at_that_point():
    gp, x, _ = random_gp()
    m = x[3]
    mean, cov, _ = gp.moment_match(m, 1e-12 * torch.eye(3, dtype=torch.float64))
    mu, var = gp.predict(m.unsqueeze(0))
    assert torch.allclose(mean, mu[0], atol=1e-8)
    assert torch.allclose(torch.diagonal(cov), var[0], atol=1e-6)


def test_posterior_mean_recovers_noiseless_training_data():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(30, 2, generator=g, dtype=torch.float64) * 4 - 2
    y = torch.stack([torch.sin(x[:, 0]) * x[:, 1], x[:, 0] ** 2], 1)
    # the default SNR limit (500) keeps a noise floor of sf / 500; noiseless data
    # deserve a looser one
    gp = GaussianProcess(snr_max=1e5)
    gp.fit(x, y)
    mu, var = gp.predict(x)
    assert torch.allclose(mu, y, atol=1e-3 * float(y.abs().max()))
    assert torch.all(var < 1e-4 * gp.signal_var)  # (almost) certain where it has seen the data


def test_bad_data_and_unfactorable_kernels_are_named():
    gp = GaussianProcess()
    x = np.zeros((5, 2))
    y = np.zeros((5, 1))
    y[2, 0] = np.nan
    with pytest.raises(GPError, match="targets hold NaN"):
        gp.fit(x, y)
    with pytest.raises(GPError, match=r"inputs \(n, D\) and targets \(n, E\)"):
        gp.fit(np.zeros((5, 2)), np.zeros((4, 1)))
    with pytest.raises(RuntimeError, match="fit the GP"):
        gp.predict(np.zeros((1, 2)))
    # duplicated inputs, no noise and no jitter allowed: the kernel is singular
    tight = GaussianProcess(max_jitter=1e-300, iterations=1)
    tight.log_ell = torch.zeros(1, 2, dtype=torch.float64)
    tight.log_sf = torch.zeros(1, dtype=torch.float64)
    tight.log_sn = torch.full((1,), -40.0, dtype=torch.float64)
    with pytest.raises(GPError, match="not positive definite"):
        tight.fit(np.ones((6, 2)), np.arange(6.0).reshape(6, 1))


def test_hyperparameters_stay_within_the_penalty():
    gp, x, _ = random_gp()
    ell = gp.lengthscales
    assert torch.all(ell < 100 * 1.5 * x.std(0))  # ls_max, with the soft penalty's give
    snr = torch.exp(gp.log_sf - gp.log_sn)
    assert torch.all(snr < 500 * 1.5)
