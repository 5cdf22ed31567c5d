"""Model Predictive Path Integral control (Williams et al. 2017, Algorithm 2).

MPPI replaces CEM's hard elite cut with a soft one: every sample votes with weight
``w_i = exp(-(C_i - min C) / lambda) / sum_j exp(-(C_j - min C) / lambda)`` and the new
plan is the weighted average. Subtracting ``min C`` changes nothing mathematically and
keeps the exponentials from underflowing.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from mbplan.planners.base import BatchSearch, Planner, Search, Slot
from mbplan.types import PlanResult


def mppi_weights(costs: Tensor, temperature: float) -> Tensor:
    """Softmax weights ``softmax(-(C - min C) / lambda)``; ``inf`` costs get weight 0.

    Args:
        costs: ``(N,)`` costs with at least one finite entry (or ``(B, N)``: each state's
            row weighted on its own).
        temperature: lambda > 0. As lambda -> 0 the weight concentrates on the cheapest
            sample; as lambda -> inf the weights become uniform.

    Returns:
        ``(N,)`` (or ``(B, N)``) non-negative weights summing to 1 (along each row).
    """
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    shifted = (costs - costs.min(dim=-1, keepdim=True).values) / temperature
    return torch.softmax(-shifted, dim=-1)


class MPPI(Planner):
    """MPPI over action sequences.

    Each iteration samples ``u_i = clip(mu + eps_i)``, ``eps_i ~ N(0, diag(sigma^2))``,
    scores ``C_i`` (plus the optional control cost
    ``gamma * lambda * sum_t mu_t^T Sigma^-1 eps_{i,t}`` of Williams et al.), and sets
    ``mu <- sum_i w_i u_i``. A convex combination of in-bound samples stays in bounds.

    Args:
        low: ``(nu,)`` lower action bounds.
        high: ``(nu,)`` upper action bounds.
        num_samples: N.
        noise_std: sigma, scalar or ``(nu,)``; default a quarter of the range.
        temperature: lambda > 0.
        iterations: weighted updates per plan (1 is classic MPPI).
        control_cost_weight: gamma of the control-cost term; 0 turns it off.
        add_mean: evaluate the current mean as one of the N candidates.
        **kwargs: ``seed``, ``generator``, ``device``, ``dtype``.
    """

    @classmethod
    def own_settings(
        cls, *, iterations: int | None, noise_std: float | None, temperature: float, elite_fraction: float
    ) -> dict[str, Any]:
        """The iterations (1 when None), the noise std and the temperature."""
        return dict(noise_std=noise_std, temperature=temperature, iterations=iterations or 1)

    def __init__(
        self,
        low: Any,
        high: Any,
        num_samples: int = 1000,
        *,
        noise_std: Any = None,
        temperature: float = 1.0,
        iterations: int = 1,
        control_cost_weight: float = 0.0,
        add_mean: bool = False,
        **kwargs: Any,
    ) -> None:
        super().__init__(low, high, **kwargs)
        if self.discrete:
            raise ValueError("MPPI needs continuous actions; use RandomShooting for Discrete spaces")
        if int(num_samples) < 1:
            raise ValueError(f"num_samples must be at least 1, got {num_samples}")
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        if int(iterations) < 1:
            raise ValueError(f"iterations must be at least 1, got {iterations}")
        if control_cost_weight < 0:
            raise ValueError(f"control_cost_weight must be >= 0, got {control_cost_weight}")
        self.num_samples = int(num_samples)
        self.noise_std = noise_std
        self.temperature = float(temperature)
        self.iterations = int(iterations)
        self.control_cost_weight = float(control_cost_weight)
        self.add_mean = add_mean

    def _search_batch(
        self,
        warm_starts: list[Tensor | None],
        horizon: int,
        generators: list[torch.Generator],
        buffer: Any,
    ) -> BatchSearch:
        """:meth:`_search` of every state at once: the sampling and the weights as one
        operation over the batch, each state's noise from its own generator and its
        weighted mean and statistics as :meth:`_search` computes them, so each state's
        result is its own search's (the tests hold them equal)."""
        if self.control_cost_weight > 0 or self._batch_proposals is not None:
            # its per-state einsum, or each state's own proposals: the states one by one
            return (yield from super()._search_batch(warm_starts, horizon, generators, buffer))
        b = len(warm_starts)
        mean = torch.stack([self.initial_mean(w, horizon) for w in warm_starts])  # (B, H, nu)
        std = self.std_tensor(self.noise_std, 0.25, horizon)  # every state's, (H, nu)
        stats: list[list[Any]] = [[] for _ in range(b)]
        best = [float("inf")] * b
        for _ in range(self.iterations):
            noise = buffer.memory_of(self.num_samples)  # (B, H, N, nu)
            for i, g in enumerate(generators):
                noise[i].normal_(generator=g)
            samples = self.sample_gaussian_(noise, mean, std)
            if self.add_mean:
                samples[:, :, 0] = mean
            costs = yield samples
            w = mppi_weights(costs, self.temperature)  # row by row
            mean = torch.stack([torch.einsum("n,hnd->hd", w[i], samples[i]) for i in range(b)])
            elite = (w * torch.nan_to_num(costs, posinf=0.0)).sum(dim=1)
            ess = w.square().sum(dim=1).reciprocal()  # 1 / sum w^2, what 1.0 / t computes
            for i, st in enumerate(self.batch_stats(costs, elite, std, ess)):
                best[i] = min(best[i], st.best_cost)
                stats[i].append(st)
        return [
            PlanResult(
                actions=self.clip(mean[i]), cost=best[i], mean=mean[i], std=std.clone(), iterations=stats[i]
            )
            for i in range(b)
        ]

    def _search(
        self, warm_start: Tensor | None, horizon: int, generator: torch.Generator, slot: Slot | None
    ) -> Search:
        mean = self.initial_mean(warm_start, horizon)
        std = self.std_tensor(self.noise_std, 0.25, horizon)
        stats = []
        best_cost = float("inf")
        share: float | None = None
        for _ in range(self.iterations):
            samples = self.sample_gaussian_(
                self.randn(horizon, self.num_samples, self.nu, generator=generator, slot=slot), mean, std
            )
            if self.add_mean:
                samples[:, 0] = mean
            samples, m = self.with_proposals(samples)
            costs = yield samples
            if self.control_cost_weight > 0:
                # gamma * lambda * sum_t mu_t^T Sigma^-1 eps_t, Williams et al. (2017) eq. 8,
                # with eps the in-bound perturbation u_i - mu actually applied.
                eps = samples - mean.unsqueeze(1)
                quad = torch.einsum("hd,hnd->n", mean / std**2, eps)
                costs = costs + self.control_cost_weight * self.temperature * quad
            w = mppi_weights(costs, self.temperature)
            if m:
                share = float(w[-m:].sum())
            mean = torch.einsum("n,hnd->hd", w, samples)
            ess = float(w.square().sum().reciprocal())  # 1 / sum w^2, what 1.0 / t computes
            st = self.stats(costs, (w * torch.nan_to_num(costs, posinf=0.0)).sum(), std, ess)
            best_cost = min(best_cost, st.best_cost)
            stats.append(st)
        return PlanResult(
            actions=self.clip(mean),
            cost=best_cost,
            mean=mean,
            std=std,
            iterations=stats,
            proposal_share=share,
        )
