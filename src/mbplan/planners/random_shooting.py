"""Random shooting: draw N action sequences, keep the cheapest one.

The simplest sampling planner and the template of the others: it asks nothing of the
model but rollouts, and every rollout is independent, so all N are one batch.
"""

from __future__ import annotations

from typing import Any, Literal

import torch
from torch import Tensor

from mbplan.planners.base import Planner, Search, Slot
from mbplan.types import PlanResult


class RandomShooting(Planner):
    """Best of N random action sequences.

    Args:
        low: ``(nu,)`` lower action bounds.
        high: ``(nu,)`` upper action bounds.
        num_samples: N, sequences drawn per plan.
        sampling: ``"uniform"`` draws every action uniformly in the bounds (integers
            for discrete spaces); ``"gaussian"`` draws around the warm start (or the
            middle of the bounds) with ``noise_std`` and clips.
        noise_std: std of the Gaussian sampling, a scalar or ``(nu,)``; default a
            quarter of the bound range.
        include_warm_start: evaluate the warm start itself as one of the N candidates,
            so a replan never returns a plan worse than the one it was given.
        **kwargs: ``discrete``, ``seed``, ``generator``, ``device``, ``dtype``
            (see :class:`~mbplan.planners.base.Planner`).
    """

    def __init__(
        self,
        low: Any,
        high: Any,
        num_samples: int = 1000,
        *,
        sampling: Literal["uniform", "gaussian"] = "uniform",
        noise_std: Any = None,
        include_warm_start: bool = True,
        **kwargs: Any,
    ) -> None:
        super().__init__(low, high, **kwargs)
        if int(num_samples) < 1:
            raise ValueError(f"num_samples must be at least 1, got {num_samples}")
        if sampling not in ("uniform", "gaussian"):
            raise ValueError(f"sampling must be 'uniform' or 'gaussian', got {sampling!r}")
        if sampling == "gaussian" and self.discrete:
            raise ValueError("gaussian sampling is for continuous actions; use 'uniform'")
        self.num_samples = int(num_samples)
        self.sampling = sampling
        self.noise_std = noise_std
        self.include_warm_start = include_warm_start

    def _sample(
        self, mean: Tensor, horizon: int, generator: torch.Generator, slot: Slot | None = None
    ) -> tuple[Tensor, Tensor]:
        """Return time-major samples ``(H, N, nu)`` (drawn into ``slot`` when given) and the
        sampling std ``(H, nu)``."""
        n = self.num_samples
        if self.sampling == "gaussian":
            std = self.std_tensor(self.noise_std, 0.25, horizon)
            samples = self.sample_gaussian_(
                self.randn(horizon, n, self.nu, generator=generator, slot=slot), mean, std
            )
            return samples, std
        span = self._span
        u = self.rand(horizon, n, self.nu, generator=generator, slot=slot)
        if self.discrete:
            samples = torch.minimum(self.low + torch.floor(u * (span + 1)), self.high)
        else:
            samples = u.mul_(span).add_(self.low)  # low + u * span, in the memory drawn into
        return samples, (span / 12**0.5).expand(horizon, self.nu)

    def _search(
        self, warm_start: Tensor | None, horizon: int, generator: torch.Generator, slot: Slot | None
    ) -> Search:
        mean = self.initial_mean(warm_start, horizon)
        samples, std = self._sample(mean, horizon, generator, slot)
        if warm_start is not None and self.include_warm_start:
            ws = torch.round(warm_start) if self.discrete else warm_start
            samples[:, 0] = ws
        samples, m = self.with_proposals(samples)
        costs = yield samples
        best = int(torch.argmin(costs))
        stats = self.stats(costs, costs[best], std)
        return PlanResult(
            actions=samples[:, best].clone(),
            cost=float(costs[best]),
            mean=mean,
            std=std.clone(),
            iterations=[stats],
            proposal_share=float(best >= samples.shape[1] - m) if m else None,
        )
