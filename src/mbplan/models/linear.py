"""An ensemble of linear (or polynomial-feature) least-squares models on bootstraps.

The lecture's lab: fit a few linear models to data from one interval and watch their
disagreement grow as you leave it. Each member solves a ridge-regularised least-squares
problem on its own bootstrap resample; its variance is its residual variance, the same
everywhere (homoscedastic).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from mbplan.models.base import Regressor, check_xy


class LinearEnsemble(Regressor):
    """E least-squares models on features ``[1, x, x^2, ..., x^degree]`` (per input).

    Args:
        in_dim: input size.
        out_dim: target size.
        num_members: E.
        degree: polynomial degree of the per-input features (1 is linear).
        ridge: L2 regularisation of the least-squares solve.
        seed: seed of the bootstraps.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        num_members: int = 5,
        degree: int = 1,
        ridge: float = 1e-6,
        seed: int = 0,
    ) -> None:
        if degree < 1 or num_members < 1 or ridge < 0:
            raise ValueError(
                f"need degree >= 1, num_members >= 1, ridge >= 0; got {degree}, {num_members}, {ridge}"
            )
        self.in_dim, self.out_dim, self.num_members = int(in_dim), int(out_dim), int(num_members)
        self.degree, self.ridge, self.seed = int(degree), float(ridge), int(seed)
        self.coef: Tensor | None = None  # (E, features, out)
        self.noise_var: Tensor | None = None  # (E, 1, out)

    def features(self, x: Tensor) -> Tensor:
        """``(..., 1 + in_dim * degree)`` polynomial features."""
        powers = [x**k for k in range(1, self.degree + 1)]
        return torch.cat([torch.ones_like(x[..., :1]), *powers], dim=-1)

    def fit(self, x: Tensor, y: Tensor, **kwargs: Any) -> dict[str, list[float]]:
        """Solve each member's least squares on a bootstrap of ``(n, in)``, ``(n, out)``.

        Returns:
            ``{"train_mse": [...]}`` per member, on its own bootstrap.
        """
        if kwargs:
            raise TypeError(f"LinearEnsemble.fit takes no options, got {sorted(kwargs)}")
        x, y = x.to(torch.float64), y.to(torch.float64)
        check_xy(x, y, self.in_dim, self.out_dim)
        g = torch.Generator().manual_seed(self.seed)
        n = x.shape[0]
        idx = torch.randint(0, n, (self.num_members, n), generator=g)
        if self.num_members == 1:
            idx = torch.arange(n).unsqueeze(0)
        phi, targets = self.features(x)[idx], y[idx]  # (E, n, f), (E, n, out)
        gram = phi.transpose(1, 2) @ phi + self.ridge * torch.eye(phi.shape[-1], dtype=phi.dtype)
        try:
            chol = torch.linalg.cholesky(gram)
        except RuntimeError as err:
            raise ValueError(
                f"least-squares normal equations cannot be factored (collinear features?): {err}"
            ) from None
        self.coef = torch.cholesky_solve(phi.transpose(1, 2) @ targets, chol)
        resid = targets - phi @ self.coef
        dof = max(n - phi.shape[-1], 1)
        self.noise_var = (resid**2).sum(dim=1, keepdim=True) / dof
        return {"train_mse": (resid**2).mean(dim=(1, 2)).tolist()}

    def predict(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and (residual) variance ``(E, B, out)``."""
        if self.coef is None or self.noise_var is None:
            raise RuntimeError("LinearEnsemble.predict called before fit")
        dtype = x.dtype
        phi = self.features(x.to(torch.float64))
        if phi.ndim == 2:
            phi = phi.unsqueeze(0).expand(self.num_members, -1, -1)
        mean = phi @ self.coef
        return mean.to(dtype), self.noise_var.expand_as(mean).to(dtype)
