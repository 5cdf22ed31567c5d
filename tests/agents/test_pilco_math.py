"""Every moment-matching piece of PILCO against Monte Carlo (>= 1e5 samples), and
autograd gradients against finite differences."""

import math

import numpy as np
import pytest
import torch

from mbplan.agents.pilco import PILCO, PILCOConfig, predict_trajectory, propagate, spec_for
from mbplan.agents.pilco_math import (
    LinearPolicy,
    RBFPolicy,
    augment_trig,
    saturating_cost_moments,
    squash,
    squash_moments,
)
from mbplan.tasks import make_task

N_MC = 200_000
F64 = torch.float64


def gaussian(d, seed, scale=0.3, jitter=0.02):
    g = torch.Generator().manual_seed(seed)
    m = torch.randn(d, generator=g, dtype=F64)
    a = scale * torch.randn(d, d, generator=g, dtype=F64)
    return m, a @ a.T + jitter * torch.eye(d, dtype=F64)


def sample(m, s, seed=0, n=N_MC):
    torch.manual_seed(seed)
    return torch.distributions.MultivariateNormal(m, s).sample((n,))


def cov_xy(x, y):
    return (x - x.mean(0)).T @ (y - y.mean(0)) / x.shape[0]


def assert_close(actual, mc, mc_samples, what, k=5.0, floor=1e-4):
    """Within k Monte Carlo standard errors (of the sampled quantity) plus a floor."""
    se = mc_samples.std(0) / math.sqrt(mc_samples.shape[0]) if mc_samples is not None else 0.0
    err = (actual - mc).abs()
    assert torch.all(err < k * se + floor), f"{what}: {actual} vs MC {mc}"


def assert_cov_close(actual, mc, what, rel=0.02, floor=1e-6):
    """Each entry within ``rel`` of the MC scale ``sqrt(var_i var_j)`` (MC error ~ 1/sqrt(N))."""
    d = torch.diagonal(mc).clamp_min(0)
    scale = torch.sqrt(torch.outer(d, d))
    assert torch.all((actual - mc).abs() < rel * scale + floor), f"{what}: {actual} vs MC {mc}"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_trig_features_are_exact(seed):
    m, s = gaussian(3, seed, scale=0.8)
    ma, sa = augment_trig(m, s, [0, 2])
    x = sample(m, s, seed)
    y = torch.cat([x, torch.sin(x[:, [0, 2]]), torch.cos(x[:, [0, 2]])], 1)
    assert_close(ma, y.mean(0), y, "mean")
    assert_cov_close(sa, torch.cov(y.T), "cov")


@pytest.mark.parametrize("seed", [0, 1])
def test_squashed_controller_outputs(seed):
    m, s = gaussian(2, seed, scale=1.0)
    u_max = torch.tensor([10.0, 2.0], dtype=F64)
    mu, su, v = squash_moments(m, s, u_max)
    x = sample(m, s, seed)
    u = squash(x, u_max)
    assert float(u.abs().max()) <= 10.0 + 1e-9  # the squash stays in the bounds
    assert_close(mu, u.mean(0), u, "mean")
    assert_cov_close(su, torch.cov(u.T), "cov")
    joint = torch.cov(torch.cat([x, u], 1).T)
    assert_cov_close(torch.cat([torch.cat([s, s @ v], 1), torch.cat([(s @ v).T, su], 1)]), joint, "cross")


@pytest.mark.parametrize("policy_kind", ["linear", "rbf"])
def test_controller_moments(policy_kind):
    m, s = gaussian(4, 3, scale=0.4)
    policy = LinearPolicy(4, 2, seed=1) if policy_kind == "linear" else RBFPolicy(4, 2, 20, seed=1)
    with torch.no_grad():
        mt, st, vt = policy.moments(m, s)
        x = sample(m, s, 1)
        t = policy(x)
    assert_close(mt, t.mean(0), t, "mean")
    assert_cov_close(st, torch.cov(t.T), "cov")
    joint = torch.cov(torch.cat([x, t], 1).T)
    assert_cov_close(torch.cat([torch.cat([s, s @ vt], 1), torch.cat([(s @ vt).T, st], 1)]), joint, "cross")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_expected_saturating_cost(seed):
    m, s = gaussian(3, seed, scale=0.3)
    z = torch.tensor([0.2, -0.1, 0.5], dtype=F64)
    c = torch.tensor([[1.0, 0.5, 0.0], [0.0, 0.0, -0.5]], dtype=F64)
    w = c.T @ c / 0.25**2
    mean, var = saturating_cost_moments(m, s, z, w)
    y = sample(m, s, seed) - z
    cost = 1 - torch.exp(-0.5 * ((y @ w) * y).sum(-1))
    assert abs(float(mean - cost.mean())) < 5 * float(cost.std()) / math.sqrt(N_MC) + 1e-4
    assert abs(float(var - cost.var())) < 0.02 * float(cost.var()) + 1e-5


def fitted_cartpole_gp(seed=0, trials=2):
    """A GP fitted to random cart-pole trials, as PILCO's first one would be."""
    agent = PILCO(
        PILCOConfig(trials=1, seed=seed, basis_functions=10), out="/tmp/unused_pilco_test", quiet=True
    )
    for _ in range(trials):
        agent.rollout(random=True)
    agent.gp.fit(np.concatenate(agent.inputs), np.concatenate(agent.targets))
    # a smooth policy (centres spread over the features, unit length-scales), so that
    # the state distribution stays unimodal enough for one Gaussian to describe it
    agent.policy = RBFPolicy(5, 1, 10, seed=seed)
    return agent


def mc_step(x, agent):
    """Sample one step of the same model: real features, policy, and a GP draw per particle."""
    spec = agent.spec
    with torch.no_grad():
        feats = spec.features(x)
        u = squash(agent.policy(feats[:, spec.policy_inputs]), torch.tensor(spec.u_max, dtype=F64))
        mu, var = agent.gp.predict(torch.cat([feats[:, spec.dyn_inputs], u], 1))
        return x + mu + var.sqrt() * torch.randn_like(mu)


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    return fitted_cartpole_gp()


def test_one_full_step_agrees_with_monte_carlo(agent):
    m = torch.tensor([0.1, -0.2, 0.3, 0.5], dtype=F64)
    s = torch.diag(torch.tensor([0.05, 0.1, 0.05, 0.1], dtype=F64)) ** 2
    with torch.no_grad():
        m1, s1 = propagate(m, s, agent.policy, agent.gp, agent.spec)
    torch.manual_seed(0)
    x1 = mc_step(sample(m, s, 0), agent)
    sd = torch.sqrt(torch.diagonal(torch.cov(x1.T)))
    # PILCO's one approximation (a joint Gaussian over state, features and action)
    # leaves the mean within 2% of a std and the covariance within 5% of its scale.
    assert torch.all((m1 - x1.mean(0)).abs() < 0.02 * sd + 1e-4), (m1, x1.mean(0))
    scale = torch.outer(sd, sd)
    assert torch.all((s1 - torch.cov(x1.T)).abs() < 0.05 * scale), (s1, torch.cov(x1.T))


def test_ten_step_cascade_agrees_with_monte_carlo(agent):
    spec = agent.spec
    with torch.no_grad():
        means, covs, costs, _ = predict_trajectory(agent.policy, agent.gp, spec, horizon=10)
    torch.manual_seed(1)
    # 20 000 particles put the Monte Carlo mean within ~0.007 std and the std within ~0.5%
    # (one standard error); the approximation's own error measured 0.2% and 1.7% at 200 000
    m0, s0 = torch.tensor(spec.init_mean, dtype=F64), spec.init_std**2 * torch.eye(4, dtype=F64)
    x = sample(m0, s0, 1, n=20_000)
    mc_costs = []
    for _ in range(10):
        x = mc_step(x, agent)
        mc_costs.append(float(spec.cost(x).mean()))
    sd = torch.sqrt(torch.diagonal(torch.cov(x.T)))
    # ten Gaussian approximations compound: means within 5% of a std, stds within 5%
    assert torch.all((means[-1] - x.mean(0)).abs() < 0.05 * sd + 1e-3), (means[-1], x.mean(0))
    assert torch.allclose(torch.sqrt(torch.diagonal(covs[-1])), sd, rtol=0.05)
    assert np.allclose(costs.numpy(), mc_costs, atol=0.01)


def test_autograd_gradient_matches_central_differences(agent):
    spec = agent.spec
    # a policy that pushes hard, so the cost depends on every parameter
    policy = RBFPolicy(5, 1, 10, seed=3)
    with torch.no_grad():
        policy.targets.mul_(30.0)
    params = list(policy.parameters())

    def total():
        return predict_trajectory(policy, agent.gp, spec, horizon=10)[2].sum()

    j = total()
    grads = torch.autograd.grad(j, params)
    checked = 0
    # The cascade's value carries rounding noise of ~5e-12 relative (the GP's latent
    # variance sf^2 - tr(K^-1 Q) is a difference of nearly equal numbers), which swamps
    # difference quotients with small steps. So: steps of 1e-3 and 2e-3 combined by
    # Richardson extrapolation (error O(h^4)), and the error measured relative to the
    # gradient's largest entry. Each tensor's 3 steepest entries are checked.
    scale = max(float(g.abs().max()) for g in grads)

    def central(flat, idx, h):
        old = float(flat[idx])
        with torch.no_grad():
            flat[idx] = old + h
            up = float(total())
            flat[idx] = old - h
            down = float(total())
            flat[idx] = old
        return (up - down) / (2 * h)

    for p, grad in zip(params, grads, strict=True):
        flat, gflat = p.data.view(-1), grad.view(-1)
        for idx in torch.argsort(gflat.abs(), descending=True)[:3].tolist():
            fd = (4 * central(flat, idx, 1e-3) - central(flat, idx, 2e-3)) / 3
            assert abs(fd - float(gflat[idx])) <= 1e-5 * scale, (p.shape, idx, fd, float(gflat[idx]), scale)
            checked += 1
    assert checked == 9


def test_specs_cost_is_the_env_cost_for_the_cart_pole():
    spec = spec_for(make_task("mbplan/CartPoleSwingUp-v0"))
    task = make_task(spec.env)
    x = torch.randn(100, 4, dtype=F64) * torch.tensor([1.0, 1.0, 3.0, 3.0], dtype=F64)
    assert torch.allclose(spec.cost(x), task.cost(x, torch.zeros(100, 1, dtype=F64), x), atol=1e-12)


def test_the_rbf_network_is_the_posterior_mean_of_its_pseudo_data():
    # weights (K_cc + 0.01^2 I)^-1 t, and at its centres it nearly returns the pseudo-targets
    centre_mean, centre_std = torch.tensor([1.0, -2.0], dtype=F64), torch.tensor([0.5, 3.0], dtype=F64)
    policy = RBFPolicy(2, 2, 6, center_mean=centre_mean, center_std=centre_std,
                       lengthscales=torch.tensor([0.7, 2.0]), seed=4)  # fmt: skip
    c, t, ell = policy.centers.detach(), policy.targets.detach(), torch.exp(policy.log_ell.detach())
    assert ell.shape == (2, 2) and torch.allclose(ell, torch.tensor([[0.7, 2.0]] * 2, dtype=F64))
    g = torch.Generator().manual_seed(4)  # the initial draws: centres, then 0.1 N(0, 1) targets
    assert torch.equal(c, centre_mean + centre_std * torch.randn(6, 2, generator=g, dtype=F64))
    assert torch.equal(t, 0.1 * torch.randn(2, 6, generator=g, dtype=F64))
    y = torch.randn(5, 2, dtype=F64)
    for a in range(2):
        k = torch.exp(-0.5 * (((c.unsqueeze(1) - c.unsqueeze(0)) / ell[a]) ** 2).sum(-1))
        w = torch.linalg.solve(k + 1e-4 * torch.eye(6, dtype=F64), t[a])
        assert torch.allclose(policy.weights[a].detach(), w, atol=1e-10)
        ky = torch.exp(-0.5 * (((y.unsqueeze(1) - c.unsqueeze(0)) / ell[a]) ** 2).sum(-1))  # (5, 6)
        assert torch.allclose(policy(y)[:, a].detach(), ky @ w, atol=1e-10)
    assert torch.allclose(policy(c)[:, 0].detach(), t[0], atol=1e-3)
    linear = LinearPolicy(3, 2, seed=5)
    g = torch.Generator().manual_seed(5)
    assert torch.equal(linear.weight.detach(), 0.1 * torch.randn(2, 3, generator=g, dtype=F64))
    assert torch.equal(linear.bias.detach(), torch.zeros(2, dtype=F64))
    assert torch.equal(LinearPolicy(3, 2).weight, LinearPolicy(3, 2, seed=0).weight)  # the default seed
    assert torch.equal(RBFPolicy(3, 2, 5).centers, RBFPolicy(3, 2, 5, seed=0).centers)
    with pytest.raises(TypeError):  # the seed is keyword-only: a positional 5 is refused, not taken as it
        LinearPolicy(3, 2, 5)
    with pytest.raises(TypeError):
        RBFPolicy(3, 2, 5, None)
    with torch.no_grad():
        linear.bias.copy_(torch.tensor([0.5, -2.0], dtype=F64))  # a trained policy's bias is not zero
        z = torch.randn(4, 3, dtype=F64)
        a, b = linear.weight, linear.bias
        assert torch.allclose(linear(z), z @ a.T + b)
        m, s = gaussian(3, 8)
        mean, cov, v = linear.moments(m, s)
        assert torch.allclose(mean, a @ m + b) and torch.allclose(cov, a @ s @ a.T) and torch.equal(v, a.T)


def test_three_angles_get_their_own_rows_and_the_exact_trig_moments():
    # E[sin x] = exp(-v/2) sin m and E[cos x] = exp(-v/2) cos m for x ~ N(m, v), each angle
    # once; three angles, where an index built as idx | a or idx ^ a would repeat rows
    m, s = gaussian(5, 9, scale=0.5)
    angles = [0, 2, 3]
    ma, sa = augment_trig(m, s, angles)
    assert ma.shape == (5 + 6,) and sa.shape == (11, 11)
    v = torch.diagonal(s)[angles]
    shrink = torch.exp(-v / 2)
    assert torch.allclose(ma, torch.cat([m, shrink * torch.sin(m[angles]), shrink * torch.cos(m[angles])]))
    assert torch.equal(sa[:5, :5], s)
    # Var[sin x] = (1 - exp(-2v) cos 2m) / 2 - E[sin x]^2, per angle
    var_sin = (1 - torch.exp(-2 * v) * torch.cos(2 * m[angles])) / 2 - (shrink * torch.sin(m[angles])) ** 2
    assert torch.allclose(torch.diagonal(sa)[5:8], var_sin)


def test_the_saturating_costs_variance_is_never_negative_at_a_known_state():
    # at zero covariance the variance is 0 in exact arithmetic and a few 1e-17 either way
    # in floating point (a quarter of these points round below 0): it is clamped at 0
    g = torch.Generator().manual_seed(3)
    s, target = torch.zeros(2, 2, dtype=F64), torch.zeros(2, dtype=F64)
    for _ in range(40):
        m = 2 * torch.randn(2, generator=g, dtype=F64)
        w = torch.diag(torch.rand(2, generator=g, dtype=F64) + 0.1)
        _, var = saturating_cost_moments(m, s, target, w)
        assert 0.0 <= float(var) < 1e-12


def test_no_angles_leave_the_state_as_it_is_and_the_squash_is_its_formula():
    m, s = gaussian(3, 7)
    ma, sa = augment_trig(m, s, [])
    assert ma is m and sa is s
    x = torch.linspace(-4, 4, 9, dtype=F64).unsqueeze(1)
    u_max = torch.tensor([2.5], dtype=F64)
    assert torch.allclose(squash(x, u_max), 2.5 * (9 * torch.sin(x) + torch.sin(3 * x)) / 8)
    assert float(squash(torch.tensor([[math.pi / 2]], dtype=F64), u_max)) == pytest.approx(2.5)
