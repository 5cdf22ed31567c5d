"""Gaussian-process dynamics and exact moment matching of the SE kernel (PILCO).

:class:`GaussianProcess` is one independent GP per output dimension, squared-
exponential kernel with automatic relevance determination (a length-scale per input)
plus Gaussian noise, in float64. Its hyperparameters maximise the log marginal
likelihood, with PILCO's soft penalty that keeps length-scales below
``ls_max`` times the input spread and the signal-to-noise ratio below ``snr_max``.
Once the data exceeds ``sparse_threshold`` points the GP turns sparse (FITC with a
seeded subset of the data as inducing inputs) so prediction and moment matching cost
``O(M)`` per input rather than ``O(n)``.

:func:`se_moment_match` is the closed form of Deisenroth & Rasmussen (2011) and
Deisenroth, Fox & Rasmussen (2015): for a Gaussian input ``x ~ N(m, S)`` the exact
mean, covariance and input-output covariance of ``f(x)`` for every output of an SE
kernel regression ``f_a(x) = sum_i beta_ai k_a(x_i, x)``. With ``ik`` (the GP's
``(K + sigma^2 I)^-1``, or its sparse counterpart) the latent posterior variance is
included; without it the function is deterministic (PILCO's RBF controller).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor


class GPError(ValueError):
    """Raised when the GP cannot be fitted (bad data or a kernel matrix that will not factor)."""


def _cholesky(k: Tensor, what: str, jitter: float, max_jitter: float) -> Tensor:
    """Cholesky factor of ``k`` (``(..., n, n)``), adding jitter until it factors."""
    eye = torch.eye(k.shape[-1], dtype=k.dtype, device=k.device)
    j = 0.0
    while True:
        chol, info = torch.linalg.cholesky_ex(k + j * eye)
        if not bool((info != 0).any()):
            return chol
        j = jitter if j == 0.0 else j * 10
        if j > max_jitter:
            raise GPError(
                f"the {what} matrix is not positive definite even with jitter {max_jitter:g} "
                "on its diagonal: duplicated inputs with tiny noise, or length-scales gone degenerate"
            )


def se_kernel(a: Tensor, b: Tensor, ell: Tensor, sf2: Tensor) -> Tensor:
    """SE-ARD kernel matrices per output.

    Args:
        a: ``(n, D)`` inputs.
        b: ``(m, D)`` inputs.
        ell: ``(E, D)`` length-scales.
        sf2: ``(E,)`` signal variances.

    Returns:
        ``(E, n, m)``.
    """
    sa = a.unsqueeze(0) / ell.unsqueeze(1)
    sb = b.unsqueeze(0) / ell.unsqueeze(1)
    d2 = (sa**2).sum(-1).unsqueeze(-1) + (sb**2).sum(-1).unsqueeze(-2) - 2 * sa @ sb.transpose(-1, -2)
    return sf2.view(-1, 1, 1) * torch.exp(-0.5 * d2.clamp_min(0.0))


def se_moment_match(
    inputs: Tensor,
    beta: Tensor,
    ell: Tensor,
    sf2: Tensor,
    m: Tensor,
    s: Tensor,
    ik: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Exact moments of ``f(x)``, ``x ~ N(m, s)``, for an SE-kernel regression.

    ``f_a(x) = sum_i beta_ai k_a(x_i, x)`` with ``k_a(x, x') = sf2_a exp(-(x - x')^T
    Lambda_a^-1 (x - x') / 2)``, ``Lambda_a = diag(ell_a^2)``. With ``ik`` the outputs are
    GP posteriors and their latent variance ``sf2_a - k^T ik_a k`` is added.

    Args:
        inputs: ``(n, D)`` support points (training or inducing inputs, RBF centres).
        beta: ``(E, n)`` weights.
        ell: ``(E, D)`` length-scales.
        sf2: ``(E,)`` signal variances.
        m: ``(D,)`` input mean.
        s: ``(D, D)`` input covariance.
        ik: optional ``(E, n, n)`` for the posterior variance.

    Returns:
        ``M (E,)`` mean, ``S (E, E)`` covariance and ``V (D, E)``, the input-output
        covariance premultiplied by ``s^-1`` (PILCO's convention, so that chaining
        through an earlier Gaussian is a matrix product).
    """
    n_out, d = ell.shape
    eye = torch.eye(d, dtype=m.dtype, device=m.device)
    nu = inputs - m  # (n, D)
    il = 1.0 / ell  # (E, D)
    scaled = nu.unsqueeze(0) * il.unsqueeze(1)  # (E, n, D), Lambda^-1/2 nu
    b = il.unsqueeze(-1) * s.unsqueeze(0) * il.unsqueeze(-2) + eye  # (E, D, D)
    t = torch.linalg.solve(b, scaled.transpose(-1, -2)).transpose(-1, -2)  # (E, n, D), scaled B^-1
    lb = torch.exp(-0.5 * (scaled * t).sum(-1)) * beta  # (E, n)
    c = sf2 / torch.sqrt(torch.linalg.det(b))  # (E,)
    mean = lb.sum(-1) * c
    v = ((t * il.unsqueeze(1)) * lb.unsqueeze(-1)).sum(1) * c.unsqueeze(-1)  # (E, D)

    # Second moments, for the pairs a <= b only (Q_ba = Q_ab^T):
    # Q_ab[i, j] = k_a(x_i, m) k_b(x_j, m) |R|^-1/2 exp(z^T R^-1 s z / 2),
    # R = s (Lambda_a^-1 + Lambda_b^-1) + I, z = Lambda_a^-1 nu_i + Lambda_b^-1 nu_j.
    # The quadratic form is split into its i-, j- and cross terms so that the only
    # (n, n) tensors are the cross term, the exponent and Q itself.
    ia, ib = torch.triu_indices(n_out, n_out, device=m.device)
    log_k = torch.log(sf2).unsqueeze(-1) - 0.5 * (scaled**2).sum(-1)  # (E, n)
    il2 = il**2  # (E, D) = diag(Lambda^-1)
    r = s.unsqueeze(0) * (il2[ia] + il2[ib]).unsqueeze(-2) + eye  # (P, D, D)
    rs = torch.linalg.solve(r, s.expand(ia.shape[0], d, d)) / 2  # R^-1 s / 2, symmetric
    za = nu.unsqueeze(0) * il2.unsqueeze(1)  # (E, n, D), Lambda^-1 nu
    za_a, za_b = za[ia], za[ib]  # (P, n, D)
    za_rs, zb_rs = za_a @ rs, za_b @ rs
    log_a = log_k[ia] + (za_rs * za_a).sum(-1) - 0.5 * torch.logdet(r).unsqueeze(-1)  # (P, n)
    log_b = log_k[ib] + (zb_rs * za_b).sum(-1)  # (P, n)
    expo = (2 * za_rs) @ za_b.transpose(-1, -2) + log_a.unsqueeze(-1)  # (P, n, n)
    expo = expo + log_b.unsqueeze(-2)
    q = torch.exp(expo)
    pair = (beta[ia] * (q @ beta[ib].unsqueeze(-1)).squeeze(-1)).sum(-1)  # beta_a^T Q_ab beta_b
    if ik is not None:
        on_diag = ia == ib
        trace = (ik[ia[on_diag]] * q[on_diag]).sum((-1, -2))  # tr(ik_a Q_aa)
        pair = pair.index_put((torch.nonzero(on_diag).flatten(),), pair[on_diag] + sf2[ia[on_diag]] - trace)
    second = torch.zeros(n_out, n_out, dtype=m.dtype, device=m.device)
    second = second.index_put((ia, ib), pair).index_put((ib, ia), pair)
    cov = second - torch.outer(mean, mean)
    cov = 0.5 * (cov + cov.T)
    return mean, cov, v.T


@dataclass
class GPFitReport:
    """What one :meth:`GaussianProcess.fit` did.

    Attributes:
        num_points: training points.
        sparse: whether the FITC approximation is in use.
        num_inducing: inducing inputs when sparse, else the number of points.
        neg_log_likelihood: per output, at the optimum (on the training subset).
        lengthscales: ``(E, D)``.
        signal_std: ``(E,)``.
        noise_std: ``(E,)``.
    """

    num_points: int
    sparse: bool
    num_inducing: int
    neg_log_likelihood: list[float]
    lengthscales: list[list[float]]
    signal_std: list[float]
    noise_std: list[float]


class GaussianProcess:
    """Independent SE-ARD Gaussian processes, one per output, in float64.

    Args:
        sparse_threshold: above this many points the GP becomes sparse (FITC); the
            hyperparameters are then fitted on a seeded subset of this size.
        num_inducing: inducing inputs of the sparse GP, a seeded subset of the data.
        ls_max: length-scales are softly kept below ``ls_max`` times the input std.
        snr_max: signal-to-noise ratio softly kept below this.
        penalty_power: sharpness of both soft limits (PILCO uses 30).
        iterations: L-BFGS iterations of the hyperparameter fit.
        jitter: first diagonal jitter tried when a kernel matrix will not factor.
        max_jitter: give up (:class:`GPError`) beyond this jitter.
        seed: seed of the subset choices.
    """

    def __init__(
        self,
        *,
        sparse_threshold: int = 300,
        num_inducing: int = 200,
        ls_max: float = 100.0,
        snr_max: float = 500.0,
        penalty_power: int = 30,
        iterations: int = 100,
        jitter: float = 1e-8,
        max_jitter: float = 1e-2,
        seed: int = 0,
    ) -> None:
        if num_inducing < 1 or sparse_threshold < num_inducing:
            raise ValueError(
                f"need 1 <= num_inducing ({num_inducing}) <= sparse_threshold ({sparse_threshold})"
            )
        if not 0.0 < jitter <= max_jitter:  # a zero jitter never grows: the ladder would not end
            raise ValueError(f"need 0 < jitter ({jitter}) <= max_jitter ({max_jitter})")
        self.sparse_threshold = int(sparse_threshold)
        self.num_inducing = int(num_inducing)
        self.ls_max, self.snr_max, self.penalty_power = float(ls_max), float(snr_max), int(penalty_power)
        self.iterations = int(iterations)
        self.jitter, self.max_jitter = float(jitter), float(max_jitter)
        self.seed = int(seed)
        self.log_ell: Tensor | None = None  # (E, D)
        self.log_sf: Tensor | None = None  # (E,)
        self.log_sn: Tensor | None = None  # (E,)
        self.support: Tensor | None = None  # (n or M, D)
        self.beta: Tensor | None = None  # (E, n or M)
        self.ik: Tensor | None = None  # (E, n or M, n or M)
        self.sparse = False

    @property
    def fitted(self) -> bool:
        """Whether :meth:`fit` has run."""
        return self.beta is not None

    @property
    def lengthscales(self) -> Tensor:
        """``(E, D)``."""
        assert self.log_ell is not None, "fit the GP first"
        return torch.exp(self.log_ell)

    @property
    def signal_var(self) -> Tensor:
        """``(E,)`` signal variances ``sf^2``."""
        assert self.log_sf is not None, "fit the GP first"
        return torch.exp(2 * self.log_sf)

    @property
    def noise_var(self) -> Tensor:
        """``(E,)`` noise variances."""
        assert self.log_sn is not None, "fit the GP first"
        return torch.exp(2 * self.log_sn)

    @staticmethod
    def _check(x: Any, y: Any) -> tuple[Tensor, Tensor]:
        xt = torch.as_tensor(np.asarray(x, dtype=np.float64))
        yt = torch.as_tensor(np.asarray(y, dtype=np.float64))
        if xt.ndim != 2 or yt.ndim != 2 or xt.shape[0] != yt.shape[0]:
            raise GPError(
                f"need inputs (n, D) and targets (n, E), got {tuple(xt.shape)} and {tuple(yt.shape)}"
            )
        if xt.shape[0] < 2:
            raise GPError(f"need at least 2 training points, got {xt.shape[0]}")
        for name, t in (("inputs", xt), ("targets", yt)):
            if not torch.isfinite(t).all():
                rows = torch.nonzero(~torch.isfinite(t).all(dim=1)).flatten()[:5].tolist()
                raise GPError(f"GP training {name} hold NaN or inf (rows {rows}...)")
        constant = torch.nonzero((yt == yt[0]).all(dim=0)).flatten().tolist()
        if constant:  # its signal and noise would fit to 0, and the kernel would not factor
            raise GPError(f"GP target columns {constant} are constant: there is nothing to fit, drop them")
        return xt, yt

    def _neg_log_lik(self, x: Tensor, y: Tensor, log_ell: Tensor, log_sf: Tensor, log_sn: Tensor) -> Tensor:
        n = x.shape[0]
        k = se_kernel(x, x, torch.exp(log_ell), torch.exp(2 * log_sf))
        k = k + torch.exp(2 * log_sn).view(-1, 1, 1) * torch.eye(n, dtype=x.dtype)
        chol = _cholesky(k, "GP kernel", self.jitter, self.max_jitter)
        alpha = torch.cholesky_solve(y.T.unsqueeze(-1), chol).squeeze(-1)  # (E, n)
        nll = 0.5 * (y.T * alpha).sum(-1) + torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
        nll = nll + 0.5 * n * math.log(2 * math.pi)
        return nll

    def _penalty(self, x_std: Tensor, log_ell: Tensor, log_sf: Tensor, log_sn: Tensor) -> Tensor:
        p = self.penalty_power
        pen = (((log_ell - torch.log(x_std)) / math.log(self.ls_max)) ** p).sum(-1)
        return pen + ((log_sf - log_sn) / math.log(self.snr_max)) ** p

    def fit(self, x: Any, y: Any) -> GPFitReport:
        """Fit the hyperparameters and precompute what prediction needs.

        Args:
            x: ``(n, D)`` inputs.
            y: ``(n, E)`` targets.

        Raises:
            GPError: on NaN/inf, mismatched shapes, or a kernel that will not factor.
        """
        xt, yt = self._check(x, y)
        n, d = xt.shape
        e = yt.shape[1]
        gen = torch.Generator().manual_seed(self.seed)
        sparse = n > self.sparse_threshold
        train_idx = torch.randperm(n, generator=gen)[: self.sparse_threshold] if sparse else torch.arange(n)
        xs, ys = xt[train_idx], yt[train_idx]
        x_std = xs.std(0).clamp_min(1e-6).expand(e, d)
        y_std = ys.std(0).clamp_min(1e-6)
        if self.log_ell is not None and self.log_ell.shape == (e, d):  # warm start from the last fit
            init = [self.log_ell.clone(), self.log_sf.clone(), self.log_sn.clone()]  # type: ignore[union-attr]
        else:
            init = [torch.log(x_std).clone(), torch.log(y_std), torch.log(y_std / 10)]
        params = [p.detach().clone().requires_grad_(True) for p in init]
        opt = torch.optim.LBFGS(params, max_iter=self.iterations, line_search_fn="strong_wolfe")

        def closure() -> Tensor:
            opt.zero_grad()
            loss = (self._neg_log_lik(xs, ys, *params) + self._penalty(x_std, *params)).sum()
            loss.backward()
            return loss

        opt.step(closure)
        with torch.no_grad():
            log_ell, log_sf, log_sn = (p.detach() for p in params)
            if not all(torch.isfinite(p).all() for p in (log_ell, log_sf, log_sn)):
                raise GPError("GP hyperparameter fit diverged (non-finite hyperparameters)")
            nll = self._neg_log_lik(xs, ys, log_ell, log_sf, log_sn)
        self.log_ell, self.log_sf, self.log_sn = log_ell, log_sf, log_sn
        self.sparse = sparse
        self._precompute(xt, yt, gen)
        assert self.support is not None
        return GPFitReport(
            num_points=n,
            sparse=sparse,
            num_inducing=int(self.support.shape[0]),
            neg_log_likelihood=nll.tolist(),
            lengthscales=self.lengthscales.tolist(),
            signal_std=torch.exp(log_sf).tolist(),
            noise_std=torch.exp(log_sn).tolist(),
        )

    def _precompute(self, x: Tensor, y: Tensor, gen: torch.Generator) -> None:
        ell, sf2, sn2 = self.lengthscales, self.signal_var, self.noise_var
        n = x.shape[0]
        if not self.sparse:
            k = se_kernel(x, x, ell, sf2) + sn2.view(-1, 1, 1) * torch.eye(n, dtype=x.dtype)
            chol = _cholesky(k, "GP kernel", self.jitter, self.max_jitter)
            self.support = x
            self.ik = torch.cholesky_inverse(chol)
            self.beta = (self.ik @ y.T.unsqueeze(-1)).squeeze(-1)
            return
        # FITC: Lambda = diag(K_ff - Q_ff) + sn^2, Q_M = K_uu + K_uf Lambda^-1 K_fu,
        # mean k_u^T Q_M^-1 K_uf Lambda^-1 y, latent var sf^2 - k_u^T (K_uu^-1 - Q_M^-1) k_u.
        xu = x[torch.randperm(n, generator=gen)[: self.num_inducing]]
        kuu = se_kernel(xu, xu, ell, sf2)
        chol_uu = _cholesky(kuu, "inducing-point kernel", max(self.jitter, 1e-10), self.max_jitter)
        kuf = se_kernel(xu, x, ell, sf2)  # (E, M, n)
        v = torch.cholesky_solve(kuf, chol_uu)  # K_uu^-1 K_uf
        qff_diag = (kuf * v).sum(-2)  # (E, n)
        lam = (sf2.view(-1, 1) - qff_diag).clamp_min(0.0) + sn2.view(-1, 1)
        qm = kuu + (kuf / lam.unsqueeze(-2)) @ kuf.transpose(-1, -2)
        chol_qm = _cholesky(qm, "FITC", self.jitter, self.max_jitter)
        self.support = xu
        self.beta = torch.cholesky_solve((kuf / lam.unsqueeze(-2)) @ y.T.unsqueeze(-1), chol_qm).squeeze(-1)
        self.ik = torch.cholesky_inverse(chol_uu) - torch.cholesky_inverse(chol_qm)

    def predict(self, x: Any) -> tuple[Tensor, Tensor]:
        """Posterior mean and latent variance at deterministic inputs.

        Args:
            x: ``(B, D)`` inputs.

        Returns:
            ``(B, E)`` means and ``(B, E)`` variances (noise excluded).
        """
        if not self.fitted:
            raise RuntimeError("fit the GP before predicting")
        assert self.support is not None and self.beta is not None and self.ik is not None
        xt = torch.as_tensor(x, dtype=torch.float64)
        if xt.ndim != 2 or xt.shape[1] != self.support.shape[1]:
            raise ValueError(f"inputs must have shape (B, D={self.support.shape[1]}), got {tuple(xt.shape)}")
        k = se_kernel(self.support, xt, self.lengthscales, self.signal_var)  # (E, n, B)
        mean = (self.beta.unsqueeze(-1) * k).sum(1).T
        var = self.signal_var.view(-1, 1) - (k * (self.ik @ k)).sum(1)
        return mean, var.T.clamp_min(0.0)

    def moment_match(self, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Exact predictive moments for ``x ~ N(m, s)``; see :func:`se_moment_match`."""
        if not self.fitted:
            raise RuntimeError("fit the GP before moment matching")
        assert self.support is not None and self.beta is not None
        return se_moment_match(self.support, self.beta, self.lengthscales, self.signal_var, m, s, self.ik)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to rebuild the fitted GP."""
        return {
            k: getattr(self, k) for k in ("log_ell", "log_sf", "log_sn", "support", "beta", "ik", "sparse")
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        for k, v in state.items():
            setattr(self, k, v)
