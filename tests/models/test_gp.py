"""The Gaussian process and its exact moment matching, against Monte Carlo."""

import numpy as np
import pytest
import torch

from mbplan.models.gp import GaussianProcess, GPError, se_kernel, se_moment_match

N_MC = 200_000


def random_gp(d=3, e=2, n=40, seed=0, **kwargs):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d, generator=g, dtype=torch.float64)
    y = torch.stack([torch.sin(x[:, 0]) + 0.3 * x[:, 1], torch.cos(x[:, 2]) * x[:, 0]], 1)[:, :e]
    y = y + 0.01 * torch.randn(n, e, generator=g, dtype=torch.float64)
    gp = GaussianProcess(seed=seed, **kwargs)
    gp.fit(x, y)
    return gp, x, y


class NoStepLBFGS(torch.optim.LBFGS):
    """L-BFGS that evaluates the loss and takes no step: the fit ends at its starting point."""

    def step(self, closure):
        return closure()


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
    tight = GaussianProcess(jitter=1e-300, max_jitter=1e-300, iterations=1)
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


def test_the_se_kernel_is_the_ard_formula_per_output():
    g = torch.Generator().manual_seed(4)
    a, b = (
        torch.randn(4, 3, generator=g, dtype=torch.float64),
        torch.randn(5, 3, generator=g, dtype=torch.float64),
    )
    ell = torch.tensor([[0.5, 1.0, 2.0], [3.0, 0.7, 1.1]], dtype=torch.float64)
    sf2 = torch.tensor([1.5, 0.2], dtype=torch.float64)
    k = se_kernel(a, b, ell, sf2)
    assert k.shape == (2, 4, 5)
    for e in range(2):
        for i in range(4):
            for j in range(5):
                d2 = (((a[i] - b[j]) / ell[e]) ** 2).sum()
                assert float(k[e, i, j]) == pytest.approx(float(sf2[e] * torch.exp(-0.5 * d2)), rel=1e-12)
    assert torch.all(se_kernel(a, a, ell, sf2).diagonal(dim1=-2, dim2=-1) == sf2.unsqueeze(-1))


def test_the_fit_maximises_the_penalised_marginal_likelihood_it_reports():
    gp, x, y = random_gp(n=30, seed=2)
    log_ell, log_sf, log_sn = gp.log_ell, gp.log_sf, gp.log_sn
    nll = gp._neg_log_lik(x, y, log_ell, log_sf, log_sn)
    k = se_kernel(x, x, gp.lengthscales, gp.signal_var) + gp.noise_var.view(-1, 1, 1) * torch.eye(30)
    for e in range(2):  # the Gaussian log marginal likelihood, written with torch's own law
        cov = k[e]
        law = torch.distributions.MultivariateNormal(torch.zeros(30, dtype=torch.float64), cov)
        assert float(nll[e]) == pytest.approx(-float(law.log_prob(y[:, e])), rel=1e-9)
    # PILCO's soft limits: ((log ell - log std x) / log ls_max)^p + ((log sf - log sn) / log snr_max)^p
    x_std = x.std(0).expand(2, 3)
    pen = gp._penalty(x_std, log_ell, log_sf, log_sn)
    ref = (((log_ell - torch.log(x_std)) / np.log(100.0)) ** 30).sum(-1) + (
        (log_sf - log_sn) / np.log(500.0)
    ) ** 30
    assert torch.allclose(pen, ref, rtol=1e-12)
    # the optimum: a nudge of any hyperparameter raises the penalised objective
    base = float((nll + pen).sum())
    for which in range(3):
        for step in (-0.05, 0.05):
            params = [log_ell.clone(), log_sf.clone(), log_sn.clone()]
            params[which] = params[which] + step
            moved = float((gp._neg_log_lik(x, y, *params) + gp._penalty(x_std, *params)).sum())
            assert moved > base
    report = gp.fit(x, y)  # a refit warm-starts at the optimum and stays there
    assert report.neg_log_likelihood == pytest.approx(nll.tolist(), rel=1e-6)
    assert (report.num_points, report.sparse, report.num_inducing) == (30, False, 30)
    assert torch.allclose(torch.tensor(report.lengthscales, dtype=torch.float64), gp.lengthscales)
    assert report.signal_std == pytest.approx(torch.exp(gp.log_sf).tolist())
    assert report.noise_std == pytest.approx(torch.exp(gp.log_sn).tolist())


def test_the_exact_posterior_is_the_textbook_one():
    gp, x, y = random_gp(n=25, seed=3)
    q = torch.randn(6, 3, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    mean, var = gp.predict(q)
    k_xx = se_kernel(x, x, gp.lengthscales, gp.signal_var) + gp.noise_var.view(-1, 1, 1) * torch.eye(25)
    k_xq = se_kernel(x, q, gp.lengthscales, gp.signal_var)
    for e in range(2):
        sol = torch.linalg.solve(k_xx[e], k_xq[e])  # (n, B)
        assert torch.allclose(mean[:, e], sol.T @ y[:, e], atol=1e-9)
        assert torch.allclose(var[:, e], gp.signal_var[e] - (k_xq[e] * sol).sum(0), atol=1e-9)


def test_fitc_with_every_point_inducing_is_the_exact_gp_and_its_subsets_are_seeded():
    # FITC's diagonal correction vanishes where every training input is an inducing one
    g = torch.Generator().manual_seed(0)
    x = torch.randn(61, 2, generator=g, dtype=torch.float64)
    y = torch.sin(x[:, :1]) + 0.05 * torch.randn(61, 1, generator=g, dtype=torch.float64)
    fitc = GaussianProcess(sparse_threshold=60, num_inducing=60, seed=1)
    report = fitc.fit(x, y)
    assert report.sparse and report.num_inducing == 60 and report.num_points == 61
    assert all(any(torch.equal(u, r) for r in x) for u in fitc.support)  # inducing = data rows
    exact = GaussianProcess(sparse_threshold=1000)
    exact.load_state_dict({**exact.state_dict(), "log_ell": fitc.log_ell, "log_sf": fitc.log_sf,
                           "log_sn": fitc.log_sn})  # fmt: skip
    exact._precompute(x, y, torch.Generator())
    q = torch.randn(8, 2, generator=g, dtype=torch.float64)
    (m_f, v_f), (m_e, v_e) = fitc.predict(q), exact.predict(q)
    assert torch.allclose(m_f, m_e, atol=1e-4) and torch.allclose(v_f, v_e, atol=1e-5)  # 61 vs 60 rows
    twin = GaussianProcess(sparse_threshold=60, num_inducing=60, seed=1)
    twin.fit(x, y)
    assert torch.equal(twin.support, fitc.support) and torch.equal(twin.beta, fitc.beta)
    other = GaussianProcess(sparse_threshold=60, num_inducing=30, seed=2)
    other.fit(x, y)
    assert other.support.shape == (30, 2) and not torch.equal(other.support, fitc.support[:30])


def test_settings_inputs_and_a_saved_gp_are_checked_and_restored():
    for kwargs in (dict(num_inducing=0), dict(sparse_threshold=10, num_inducing=11)):
        with pytest.raises(ValueError, match=r"need 1 <= num_inducing"):
            GaussianProcess(**kwargs)
    GaussianProcess(sparse_threshold=10, num_inducing=10)
    GaussianProcess(num_inducing=1)
    for kwargs in (dict(jitter=0.0), dict(jitter=-1e-8), dict(jitter=1e-3, max_jitter=1e-4)):
        with pytest.raises(ValueError, match=r"need 0 < jitter"):  # jitter 0 would retry 0 forever
            GaussianProcess(**kwargs)
    GaussianProcess(jitter=1e-4, max_jitter=1e-4)
    gp = GaussianProcess()
    with pytest.raises(GPError, match="at least 2 training points, got 1"):
        gp.fit(np.zeros((1, 2)), np.zeros((1, 1)))
    gp.fit(np.zeros((2, 2)) + [[0.0, 1.0], [1.0, 0.0]], np.array([[0.0], [1.0]]))  # two suffice
    x = np.zeros((5, 2))
    x[3, 1] = np.inf
    with pytest.raises(GPError, match=r"inputs hold NaN or inf \(rows \[3\]"):
        GaussianProcess().fit(x, np.zeros((5, 1)))
    with pytest.raises(GPError, match=r"target columns \[1\] are constant"):  # not "not positive definite"
        GaussianProcess().fit(np.arange(10.0).reshape(5, 2), np.c_[np.arange(5.0), np.full(5, 2.0)])
    for bad_x, bad_y in ((np.zeros(3), np.zeros((3, 1))), (np.zeros((5, 2, 1)), np.zeros((5, 1))),
                         (np.zeros((5, 2)), np.zeros(5)), (np.zeros((5, 2)), np.zeros((4, 1)))):  # fmt: skip
        with pytest.raises(GPError, match=r"inputs \(n, D\) and targets \(n, E\)"):
            GaussianProcess().fit(bad_x, bad_y)
    with pytest.raises(RuntimeError, match="before moment matching"):
        GaussianProcess().moment_match(torch.zeros(2), torch.eye(2))
    fitted, xs, _ = random_gp(n=20)
    for shape in ((4,), (4, 2), (4, 4)):
        with pytest.raises(ValueError, match=r"inputs must have shape \(B, D=3\)"):
            fitted.predict(np.zeros(shape))
    copy = GaussianProcess()
    copy.load_state_dict(fitted.state_dict())
    assert copy.fitted and copy.sparse == fitted.sparse
    for a, b in zip(copy.predict(xs), fitted.predict(xs), strict=True):
        assert torch.equal(a, b)


def test_gp_py_survivors_fitc_formula_pilcos_start_defaults_and_the_kernels_ceiling(monkeypatch):
    """gp.py's mutants its mutation session let live (docs/testing.md): each assertion kills some."""
    # FITC with fewer inducing points than data, against Snelson and Ghahramani's formulas
    # written out densely: Lambda = diag(K_ff - Q_ff) + sn^2, Sigma^-1 = K_uu + K_uf Lambda^-1 K_fu
    g = torch.Generator().manual_seed(4)
    x = torch.randn(50, 2, generator=g, dtype=torch.float64)
    y = torch.stack([torch.sin(2 * x[:, 0]), torch.cos(2 * x[:, 1])], 1)
    y = y + 0.05 * torch.randn(50, 2, generator=g, dtype=torch.float64)
    gp = GaussianProcess(sparse_threshold=40, num_inducing=6, seed=0)
    assert gp.fit(x, y).sparse
    q = torch.randn(7, 2, generator=g, dtype=torch.float64)
    mean, var = gp.predict(q)
    xu, ell, sf2, sn2 = gp.support, gp.lengthscales, gp.signal_var, gp.noise_var
    for e in range(2):

        def k(a, b, e=e):
            return se_kernel(a, b, ell[e : e + 1], sf2[e : e + 1])[0]

        kuu, kuf, kuq = k(xu, xu), k(xu, x), k(xu, q)
        qff = kuf.T @ torch.linalg.solve(kuu, kuf)
        lam = torch.diagonal(k(x, x) - qff) + sn2[e]
        q_m = kuu + (kuf / lam) @ kuf.T  # Sigma^-1; condition ~1e10 here, so solves, not inverses
        want_mean = kuq.T @ torch.linalg.solve(q_m, (kuf / lam) @ y[:, e])
        want_var = sf2[e] - (kuq * (torch.linalg.solve(kuu, kuq) - torch.linalg.solve(q_m, kuq))).sum(0)
        torch.testing.assert_close(mean[:, e], want_mean, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(var[:, e], want_var.clamp_min(0.0), rtol=1e-5, atol=1e-6)

    # PILCO's start for the hyperparameter fit: length-scales the inputs' std (a constant
    # input's floored at 1e-6), signal std the targets' std, noise std a tenth of it
    monkeypatch.setattr(torch.optim, "LBFGS", NoStepLBFGS)
    xs = torch.cat([x[:30], torch.zeros(30, 1, dtype=torch.float64)], 1)  # a constant third input
    ys = 0.3 * y[:30]  # target std below 1
    start = GaussianProcess()
    start.fit(xs, ys)
    x_std, y_std = xs.std(0).clamp_min(1e-6), ys.std(0)
    torch.testing.assert_close(start.log_ell, torch.log(x_std).expand(2, 3))
    torch.testing.assert_close(start.log_sf, torch.log(y_std))
    torch.testing.assert_close(start.log_sn, torch.log(y_std / 10))
    monkeypatch.undo()

    # the documented defaults, keyword-only
    d = GaussianProcess()
    assert (d.sparse_threshold, d.num_inducing, d.ls_max, d.snr_max, d.penalty_power, d.iterations) == (
        300, 200, 100.0, 500.0, 30, 100)  # fmt: skip
    assert (d.jitter, d.max_jitter, d.seed) == (1e-8, 1e-2, 0)
    with pytest.raises(TypeError):
        GaussianProcess(300)  # type: ignore[misc]

    # the kernel never exceeds its signal variance, even where the expanded squared
    # distance rounds below zero (inputs near 1e6: rounding of ~5e-4 either way)
    big = 1e6 + torch.randn(20, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    kbig = se_kernel(big, big, torch.ones(1, 2, dtype=torch.float64), torch.ones(1, dtype=torch.float64))
    assert kbig.max() <= 1.0


def test_gp_py_survivors_the_sparse_fits_subset_the_jitter_ladder_and_the_rows_named():
    """More of gp.py's surviving mutants (docs/testing.md): each assertion kills one."""
    from mbplan.models.gp import _cholesky

    # above the threshold, the hyperparameters are fitted on a seeded subset of that size:
    # the same as an exact GP's fit on that subset
    g = torch.Generator().manual_seed(2)
    x = torch.randn(40, 2, generator=g, dtype=torch.float64)
    y = torch.sin(x[:, :1]) + 0.05 * torch.randn(40, 1, generator=g, dtype=torch.float64)
    sparse = GaussianProcess(sparse_threshold=30, num_inducing=10, seed=3)
    assert sparse.fit(x, y).sparse
    rows = torch.randperm(40, generator=torch.Generator().manual_seed(3))[:30]
    exact = GaussianProcess(seed=3)
    exact.fit(x[rows], y[rows])
    for a, b in (
        (sparse.log_ell, exact.log_ell),
        (sparse.log_sf, exact.log_sf),
        (sparse.log_sn, exact.log_sn),
    ):
        torch.testing.assert_close(a, b)
    # the jitter grows tenfold up to max_jitter, which is tried itself: a matrix whose
    # smallest eigenvalue is -5e-3 factors with 1e-2 on its diagonal
    q = torch.linalg.qr(torch.randn(4, 4, generator=g, dtype=torch.float64))[0]
    k = q @ torch.diag(torch.tensor([-5e-3, 1.0, 2.0, 3.0], dtype=torch.float64)) @ q.T
    chol = _cholesky(k, "test", 1e-8, 1e-2)
    torch.testing.assert_close(chol @ chol.T, k + 1e-2 * torch.eye(4, dtype=torch.float64))
    with pytest.raises(GPError, match="even with jitter 0.001"):
        _cholesky(k, "test", 1e-8, 1e-3)
    # the rows holding NaN are named, the first five of them
    bad = np.zeros((9, 2))
    bad[[1, 2, 4, 5, 7, 8], 0] = np.nan
    with pytest.raises(GPError, match=r"rows \[1, 2, 4, 5, 7\]\.\.\."):
        GaussianProcess().fit(bad, np.zeros((9, 1)))


def test_gp_py_survivors_shapes_refits_of_other_sizes_and_the_threshold_itself():
    """gp.py's surviving mutants of its shape checks and warm start (docs/testing.md)."""
    g = torch.Generator().manual_seed(5)
    # targets of three dimensions, or fewer rows than the inputs, are named too
    for bad_x, bad_y in ((np.zeros((5, 2)), np.zeros((5, 1, 1))), (np.zeros((4, 2)), np.zeros((5, 1)))):
        with pytest.raises(GPError, match=r"inputs \(n, D\) and targets \(n, E\)"):
            GaussianProcess().fit(bad_x, bad_y)
    fitted, _, _ = random_gp(n=20)
    with pytest.raises(ValueError, match=r"inputs must have shape \(B, D=3\)"):
        fitted.predict(np.zeros((4, 3, 1)))
    # more than 256 rows or input dimensions (CPython caches the small integers, so an
    # identity test for equal sizes passes below 257 and fails above)
    x = torch.randn(300, 2, generator=g, dtype=torch.float64)
    big_n = GaussianProcess(sparse_threshold=30, num_inducing=10, iterations=3)
    assert big_n.fit(x, torch.sin(x[:, :1])).num_points == 300
    wide = torch.randn(12, 260, generator=g, dtype=torch.float64)
    big_d = GaussianProcess(iterations=1)
    big_d.fit(wide, wide[:, :1])
    assert big_d.predict(wide[:3])[0].shape == (3, 1)
    # exactly sparse_threshold points are still the exact GP
    x30 = torch.randn(30, 2, generator=g, dtype=torch.float64)
    assert not GaussianProcess(sparse_threshold=30, num_inducing=10).fit(x30, x30[:, :1]).sparse
    # a refit on data of other sizes starts afresh, as a new GP would, not from the old fit
    refit = GaussianProcess()
    refit.fit(x30, x30[:, :1])
    x3 = torch.randn(30, 3, generator=g, dtype=torch.float64)
    y3 = torch.stack([torch.sin(x3[:, 0]), torch.cos(x3[:, 1])], 1)
    refit.fit(x3, y3)
    fresh = GaussianProcess()
    fresh.fit(x3, y3)
    torch.testing.assert_close(refit.log_ell, fresh.log_ell)
    torch.testing.assert_close(refit.log_sn, fresh.log_sn)
    refit.fit(x30, x30[:, :1])  # and back to the smaller sizes
    back = GaussianProcess()
    back.fit(x30, x30[:, :1])
    torch.testing.assert_close(refit.log_ell, back.log_ell)
    assert GaussianProcess().sparse is False  # an unfitted GP is no sparse one


def test_gp_py_survivors_variances_stay_variances_and_a_tiny_targets_start(monkeypatch):
    """gp.py's survivors in its floors (docs/testing.md): a predicted variance is >= 0 where
    FITC's K_uu^-1 - Q_M^-1 rounds it below (by up to 1e-3 here: K_uu's condition ~1e9),
    and a target std below 1e-6 starts the fit at 1e-6."""
    g = torch.Generator().manual_seed(1)
    x = torch.randn(80, 2, generator=g, dtype=torch.float64)
    fitc = GaussianProcess(sparse_threshold=40, num_inducing=20, seed=1)
    fitc.fit(x, torch.sin(x[:, :1]))
    _, var = fitc.predict(torch.cat([x, fitc.support]))
    assert (var >= 0).all()

    tiny = GaussianProcess()
    y = torch.cat([torch.sin(x[:30, :1]), 1e-7 * torch.randn(30, 1, generator=g, dtype=torch.float64)], 1)
    monkeypatch.setattr(torch.optim, "LBFGS", NoStepLBFGS)
    tiny.fit(x[:30], y)
    assert tiny.log_sf[1] == pytest.approx(np.log(1e-6)) and tiny.log_sn[1] == pytest.approx(np.log(1e-7))
