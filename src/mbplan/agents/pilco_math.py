"""PILCO's analytic policy evaluation: Gaussian states pushed through policy and GP.

Every function takes a Gaussian ``N(m, s)`` and returns exact moments of a nonlinear
function of it (or, for the GP step, PILCO's moment-matched Gaussian), in float64 and
differentiable by autograd. Cross-covariances with a Gaussian input come from Stein's
lemma, ``Cov[x, g(x)] = s E[grad g]``, so no singular covariance is ever inverted.

One step (Deisenroth, Fox & Rasmussen 2015, section 3):

1. append ``sin`` and ``cos`` of the angles to the state (:func:`augment_trig`);
2. the controller's pre-action for the policy features (linear or RBF network),
   squashed into ``[-u_max, u_max]`` by ``u_max (9 sin x + sin 3x) / 8``
   (:func:`squash_moments`);
3. the GP's moment-matched state difference for ``(features, action)``;
4. ``m' = m + mu_delta``, ``s' = s + S_delta + C + C^T`` with ``C = Cov[x, delta]``.

The cost of a state is PILCO's saturating ``1 - exp(-(y - z)^T W (y - z) / 2)`` of
features ``y``; its expectation and variance under a Gaussian are closed-form
(:func:`saturating_cost_moments`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from mbplan.models.gp import se_kernel, se_moment_match


def gaussian_sin(m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``sin z`` for ``z ~ N(m, s)``.

    Args:
        m: ``(k,)``.
        s: ``(k, k)``.

    Returns:
        ``E[sin z] (k,)``, ``Cov[sin z] (k, k)`` and ``E[cos z] (k,)``; by Stein's lemma
        ``Cov[z, sin z] = s diag(E[cos z])``.
    """
    d = torch.diagonal(s)
    mean = torch.exp(-d / 2) * torch.sin(m)
    e_cos = torch.exp(-d / 2) * torch.cos(m)
    dsum = d.unsqueeze(0) + d.unsqueeze(1)
    minus = torch.exp(-(dsum - 2 * s) / 2) * torch.cos(m.unsqueeze(1) - m.unsqueeze(0))
    plus = torch.exp(-(dsum + 2 * s) / 2) * torch.cos(m.unsqueeze(1) + m.unsqueeze(0))
    cov = 0.5 * (minus - plus) - torch.outer(mean, mean)
    return mean, 0.5 * (cov + cov.T), e_cos


def augment_trig(m: Tensor, s: Tensor, angles: list[int]) -> tuple[Tensor, Tensor]:
    """Append ``sin`` then ``cos`` of each angle dimension to a Gaussian state.

    Args:
        m: ``(d,)`` state mean.
        s: ``(d, d)`` state covariance.
        angles: indices of the angle dimensions.

    Returns:
        ``(d + 2a,)`` mean and ``(d + 2a, d + 2a)`` covariance of
        ``(x, sin x_angles, cos x_angles)`` (the trig part exact, the joint Gaussian
        PILCO's approximation).
    """
    if not angles:
        return m, s
    a = len(angles)
    d = m.shape[0]
    t = torch.zeros(2 * a, d, dtype=m.dtype, device=m.device)
    idx = torch.arange(a)
    t[idx, angles] = 1.0
    t[idx + a, angles] = 1.0
    offset = torch.cat([torch.zeros(a), torch.full((a,), math.pi / 2)]).to(m)  # cos x = sin(x + pi/2)
    mz, sz = t @ m + offset, t @ s @ t.T
    my, sy, e_cos = gaussian_sin(mz, sz)
    cross = s @ t.T * e_cos.unsqueeze(0)  # Cov[x, sin z] = s T^T diag(E cos z)
    top = torch.cat([s, cross], dim=1)
    bottom = torch.cat([cross.T, sy], dim=1)
    return torch.cat([m, my]), torch.cat([top, bottom], dim=0)


def squash_moments(m: Tensor, s: Tensor, u_max: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``u = u_max (9 sin x + sin 3x) / 8`` for ``x ~ N(m, s)``.

    Args:
        m: ``(nu,)`` pre-action mean.
        s: ``(nu, nu)`` pre-action covariance.
        u_max: ``(nu,)`` bounds.

    Returns:
        ``E[u] (nu,)``, ``Cov[u] (nu, nu)`` and ``V = s^-1 Cov[x, u] (nu, nu)``.
    """
    nu = m.shape[0]
    eye = torch.eye(nu, dtype=m.dtype, device=m.device)
    t = torch.cat([eye, 3 * eye], dim=0)  # z = (x, 3x)
    w = torch.cat([9 * torch.diag(u_max), torch.diag(u_max)], dim=1) / 8  # u = w sin z
    mz, sz, e_cos = gaussian_sin(t @ m, t @ s @ t.T)
    v = t.T @ (e_cos.unsqueeze(1) * w.T)  # T^T diag(E cos z) w^T
    return w @ mz, w @ sz @ w.T, v


def squash(x: Tensor, u_max: Tensor) -> Tensor:
    """``u_max (9 sin x + sin 3x) / 8``, elementwise; maps the reals onto ``[-u_max, u_max]``."""
    return u_max * (9 * torch.sin(x) + torch.sin(3 * x)) / 8


class LinearPolicy(nn.Module):
    """Pre-action ``A y + b`` of the policy features ``y``.

    Args:
        in_dim: feature dimension.
        nu: action dimension.
        seed: initial weights' seed (small random ``A``, zero ``b``).
    """

    def __init__(self, in_dim: int, nu: int, *, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.weight = nn.Parameter(0.1 * torch.randn(nu, in_dim, generator=g, dtype=torch.float64))
        self.bias = nn.Parameter(torch.zeros(nu, dtype=torch.float64))

    def forward(self, y: Tensor) -> Tensor:
        """``(B, in_dim) -> (B, nu)`` pre-actions."""
        return y @ self.weight.T + self.bias

    def moments(self, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Exact ``(mean, cov, s^-1 Cov[y, pre-action])`` for ``y ~ N(m, s)``."""
        return self.weight @ m + self.bias, self.weight @ s @ self.weight.T, self.weight.T


class RBFPolicy(nn.Module):
    """PILCO's RBF network: the posterior mean of a GP fitted to pseudo-data.

    The pre-action is ``sum_i w_i exp(-|(y - c_i) / ell|^2 / 2)`` with weights
    ``w = (K_cc + sigma^2 I)^-1 t``: the parameters are the centres ``c`` (pseudo-inputs),
    their pseudo-targets ``t`` and the length-scales ``ell``, as in PILCO. Each
    pseudo-target sets the output near its centre, which conditions the optimisation
    far better than free weights of overlapping basis functions. Its moments under a
    Gaussian are :func:`~mbplan.models.gp.se_moment_match` without variance.

    Args:
        in_dim: feature dimension.
        nu: action dimension.
        num_basis: B, the number of centres.
        center_mean: ``(in_dim,)`` mean of the initial centres.
        center_std: ``(in_dim,)`` spread of the initial centres.
        lengthscales: ``(in_dim,)`` initial length-scales (default: ones).
        noise: the pseudo-data's noise std ``sigma`` (PILCO: 0.01).
        seed: initial parameters' seed (pseudo-targets ``0.1 N(0, 1)``).
    """

    def __init__(
        self,
        in_dim: int,
        nu: int,
        num_basis: int,
        *,
        center_mean: Tensor | None = None,
        center_std: Tensor | None = None,
        lengthscales: Tensor | None = None,
        noise: float = 0.01,
        seed: int = 0,
    ) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        mu = torch.zeros(in_dim, dtype=torch.float64) if center_mean is None else center_mean.double()
        sd = torch.ones(in_dim, dtype=torch.float64) if center_std is None else center_std.double()
        ell = torch.ones(in_dim, dtype=torch.float64) if lengthscales is None else lengthscales.double()
        self.centers = nn.Parameter(
            mu + sd * torch.randn(num_basis, in_dim, generator=g, dtype=torch.float64)
        )
        self.log_ell = nn.Parameter(torch.log(ell).expand(nu, in_dim).clone())
        self.targets = nn.Parameter(0.1 * torch.randn(nu, num_basis, generator=g, dtype=torch.float64))
        self.noise = float(noise)

    @property
    def weights(self) -> Tensor:
        """``(nu, B)`` the network's weights ``(K_cc + sigma^2 I)^-1 t``."""
        ell = torch.exp(self.log_ell)
        ones = torch.ones(ell.shape[0], dtype=ell.dtype)
        k = se_kernel(self.centers, self.centers, ell, ones)
        k = k + self.noise**2 * torch.eye(k.shape[-1], dtype=k.dtype)
        return torch.linalg.solve(k, self.targets.unsqueeze(-1)).squeeze(-1)

    def forward(self, y: Tensor) -> Tensor:
        """``(B, in_dim) -> (B, nu)`` pre-actions."""
        ell = torch.exp(self.log_ell)
        k = se_kernel(self.centers, y, ell, torch.ones(ell.shape[0], dtype=ell.dtype))  # (nu, B, batch)
        return (k * self.weights.unsqueeze(-1)).sum(1).T

    def moments(self, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Exact ``(mean, cov, s^-1 Cov[y, pre-action])`` for ``y ~ N(m, s)``."""
        ones = torch.ones(self.targets.shape[0], dtype=m.dtype, device=m.device)
        return se_moment_match(self.centers, self.weights, torch.exp(self.log_ell), ones, m, s)


def saturating_cost_moments(m: Tensor, s: Tensor, target: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and variance of ``1 - exp(-(y - z)^T W (y - z) / 2)`` for ``y ~ N(m, s)``.

    ``E[exp(-(y - z)^T W (y - z) / 2)] = |I + s W|^-1/2 exp(-(m - z)^T W (I + s W)^-1 (m - z) / 2)``;
    the second moment is the same expression with ``2W``.
    """
    eye = torch.eye(m.shape[0], dtype=m.dtype, device=m.device)
    diff = m - target

    def e_exp(wk: Tensor) -> Tensor:
        a = eye + s @ wk
        return torch.exp(-0.5 * diff @ wk @ torch.linalg.solve(a, diff)) / torch.sqrt(torch.linalg.det(a))

    first = e_exp(w)
    second = e_exp(2 * w)
    return 1 - first, (second - first**2).clamp_min(0.0)
