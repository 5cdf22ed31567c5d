"""The Cross-Entropy Method and its iCEM refinements.

CEM keeps a diagonal Gaussian over action sequences, samples N candidates, keeps the K
cheapest (the elites) and refits the Gaussian to them, round after round (Rubinstein
1999; as used in PETS, Chua et al. 2018). iCEM (Pinneri et al. 2020, "Sample-efficient
Cross-Entropy Method for Real-time Planning") adds colored (power-law) noise along
time, keeps a fraction of the elites across iterations and time steps, shrinks the
population each iteration, adds the mean as a candidate and returns the best sequence
seen.
"""

from __future__ import annotations

import math
from collections.abc import Generator
from typing import Any

import torch
from torch import Tensor

from mbplan.planners.base import Planner, Search, Slot
from mbplan.types import PlanResult


def cem_refit(samples: Tensor, costs: Tensor, num_elites: int) -> tuple[Tensor, Tensor]:
    """One CEM refit: the mean and population variance of the ``num_elites`` cheapest.

    Ties are broken by sample order (a stable sort), so the result is deterministic.

    Args:
        samples: ``(N, ...)`` candidates.
        costs: ``(N,)`` their costs (lower is better).
        num_elites: K, with ``1 <= K <= N``.

    Returns:
        ``(mean, var)``, each of shape ``samples.shape[1:]``:
        ``mu = (1/K) sum_k e_k`` and ``var = (1/K) sum_k (e_k - mu)^2``.
    """
    n = samples.shape[0]
    if costs.shape != (n,):
        raise ValueError(f"costs must have shape ({n},), got {tuple(costs.shape)}")
    if not 1 <= num_elites <= n:
        raise ValueError(f"num_elites must be in [1, {n}], got {num_elites}")
    order = torch.argsort(costs, stable=True)[:num_elites]
    elites = samples[order]
    mean = elites.mean(dim=0)
    var = (elites - mean).square().mean(dim=0)
    return mean, var


def colored_noise(
    beta: float,
    horizon: int,
    batch: int,
    nu: int,
    *,
    generator: torch.Generator,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Unit-variance Gaussian noise whose power spectrum falls as ``1 / f^beta`` in time.

    ``beta = 0`` is white noise; iCEM uses ``beta`` around 2-4, which gives smooth,
    low-frequency action sequences.

    Args:
        beta: spectral exponent, ``>= 0``.
        horizon: H, the time axis.
        batch: N, independent sequences.
        nu: action dimension.
        generator: source of randomness.
        device: output device.
        dtype: output dtype.

    Returns:
        Time-major noise ``(H, N, nu)`` with zero mean and unit variance per entry.
    """
    if beta == 0 or horizon == 1:
        return torch.randn(horizon, batch, nu, generator=generator, device=device, dtype=dtype)
    freqs = torch.fft.rfftfreq(horizon, device=device, dtype=torch.float64)
    freqs[0] = 1.0 / horizon  # the DC bin gets the lowest real frequency's scale
    scale = freqs ** (-beta / 2.0)
    nf = freqs.numel()
    re = torch.randn(batch, nu, nf, generator=generator, device=device, dtype=torch.float64)
    im = torch.randn(batch, nu, nf, generator=generator, device=device, dtype=torch.float64)
    # The DC bin (and the Nyquist bin for even H) is real; interior bins carry half
    # the power in each of the real and imaginary parts.
    real_bins = torch.zeros(nf, dtype=torch.bool, device=device)
    real_bins[0] = True
    if horizon % 2 == 0:
        real_bins[-1] = True
    half = torch.where(real_bins, 1.0, 0.5**0.5).to(torch.float64)
    spec = torch.complex(re * half, torch.where(real_bins, 0.0, 1.0) * im * half) * scale
    x = torch.fft.irfft(spec, n=horizon, dim=-1, norm="ortho")
    weights = torch.where(real_bins, 1.0, 2.0).to(torch.float64)
    var = (weights * scale**2).sum() / horizon
    x = x / var.sqrt()
    return x.permute(2, 0, 1).to(dtype).contiguous()


class CEM(Planner):
    """Cross-Entropy Method over action sequences, with the iCEM options.

    Each iteration ``i`` samples ``N_i = max(N * decay^-i, 2K)`` sequences from
    ``N(mu, diag(sigma^2))`` (clipped to the bounds), scores them, refits to the K
    elites with :func:`cem_refit`, and smooths: ``mu <- alpha mu + (1 - alpha) mu_elite``
    and likewise for ``sigma``, floored at ``min_std``.

    Args:
        low: ``(nu,)`` lower action bounds.
        high: ``(nu,)`` upper action bounds.
        num_samples: N, the population of the first iteration.
        elite_fraction: K as a fraction of N (ignored if ``num_elites`` is given).
        num_elites: K directly.
        iterations: refits per plan.
        alpha: smoothing, the weight kept on the previous mean and std (PETS: 0.1).
        init_std: initial std, scalar or ``(nu,)``; default a quarter of the range
            (PETS's variance ``(high - low)^2 / 16``).
        min_std: floor on the std so the cloud cannot collapse to a point.
        return_best: return the best sequence seen instead of the final mean.
        noise_beta: colored-noise exponent (iCEM); 0 is white noise.
        keep_elite_fraction: fraction of the elites carried to the next iteration and,
            shifted by the executed steps, to the next plan (iCEM).
        population_decay: gamma >= 1, shrinking factor of N per iteration (iCEM).
        add_mean: evaluate the mean as a candidate in the last iteration (iCEM).
        **kwargs: ``seed``, ``generator``, ``device``, ``dtype``.
    """

    @classmethod
    def own_settings(
        cls, *, iterations: int | None, noise_std: float | None, temperature: float, elite_fraction: float
    ) -> dict[str, Any]:
        """The iterations (when given), the initial std (``noise_std``) and the elite fraction."""
        extra = {} if iterations is None else {"iterations": iterations}
        return dict(init_std=noise_std, elite_fraction=elite_fraction, **extra)

    def __init__(
        self,
        low: Any,
        high: Any,
        num_samples: int = 500,
        *,
        elite_fraction: float = 0.1,
        num_elites: int | None = None,
        iterations: int = 5,
        alpha: float = 0.1,
        init_std: Any = None,
        min_std: float = 1e-3,
        return_best: bool = False,
        noise_beta: float = 0.0,
        keep_elite_fraction: float = 0.0,
        population_decay: float = 1.0,
        add_mean: bool = False,
        **kwargs: Any,
    ) -> None:
        super().__init__(low, high, **kwargs)
        if self.discrete:
            raise ValueError("CEM needs continuous actions; use RandomShooting for Discrete spaces")
        if int(num_samples) < 2:
            raise ValueError(f"num_samples must be at least 2, got {num_samples}")
        if num_elites is None:
            if not 0.0 < elite_fraction <= 1.0:
                raise ValueError(f"elite_fraction must be in (0, 1], got {elite_fraction}")
            num_elites = max(1, int(round(elite_fraction * num_samples)))
        if not 1 <= int(num_elites) <= int(num_samples):
            raise ValueError(f"num_elites must be in [1, num_samples={num_samples}], got {num_elites}")
        if int(iterations) < 1:
            raise ValueError(f"iterations must be at least 1, got {iterations}")
        if not 0.0 <= alpha < 1.0:
            raise ValueError(f"alpha must be in [0, 1), got {alpha}")
        if min_std < 0:
            raise ValueError(f"min_std must be >= 0, got {min_std}")
        if noise_beta < 0:
            raise ValueError(f"noise_beta must be >= 0, got {noise_beta}")
        if not 0.0 <= keep_elite_fraction <= 1.0:
            raise ValueError(f"keep_elite_fraction must be in [0, 1], got {keep_elite_fraction}")
        if population_decay < 1.0:
            raise ValueError(f"population_decay must be >= 1, got {population_decay}")
        self.num_samples = int(num_samples)
        self.num_elites = int(num_elites)
        self.iterations = int(iterations)
        self.alpha = float(alpha)
        self.init_std = init_std
        self.min_std = float(min_std)
        self.return_best = return_best
        self.noise_beta = float(noise_beta)
        self.keep_elite_fraction = float(keep_elite_fraction)
        self.population_decay = float(population_decay)
        self.add_mean = add_mean
        self._kept: Tensor | None = None  # time-major (H, k, nu) elites of the last plan
        self._kept_states: dict[int, Tensor | None] = {}  # a batch's states 1, 2, ... (state 0's is _kept)

    def reset(self) -> None:
        """Drop the elites kept from the previous plan (of every state of a batch)."""
        self._kept = None
        self._kept_states = {}

    def reset_states(self, states: list[int]) -> None:
        """Drop the kept elites of these states of a batch (their episodes start again)."""
        for b in states:
            if b == 0:
                self._kept = None
            else:
                self._kept_states.pop(b, None)

    def _shifted(self, kept: Tensor | None, steps: int) -> Tensor | None:
        if kept is None or steps <= 0:
            return kept
        h, k, nu = kept.shape
        steps = min(steps, h)
        pad = self.center.expand(steps, k, nu)
        return torch.cat([kept[steps:], pad], dim=0)

    def advance(self, steps: int = 1) -> None:
        """Shift kept elites by the executed steps, padding the tail with the bound centre."""
        self._kept = self._shifted(self._kept, steps)
        self._kept_states = {b: self._shifted(k, steps) for b, k in self._kept_states.items()}

    def population(self, iteration: int) -> int:
        """``N_i = max(N * decay^-i, 2K)`` (capped at N)."""
        n = self.num_samples * self.population_decay ** (-iteration)
        return int(min(self.num_samples, max(round(n), 2 * self.num_elites)))

    def _search(
        self, warm_start: Tensor | None, horizon: int, generator: torch.Generator, slot: Slot | None
    ) -> Search:
        result, self._kept = yield from self._search_kept(warm_start, horizon, generator, self._kept)
        return result

    def _state_search(
        self,
        state: int,
        warm_start: Tensor | None,
        horizon: int,
        generator: torch.Generator,
        slot: Slot | None,
    ) -> Search:
        """State ``state``'s search of a batch, with its own kept elites."""
        if state == 0:
            return (yield from self._search(warm_start, horizon, generator, slot))
        kept_in = self._kept_states.get(state)
        result, kept = yield from self._search_kept(warm_start, horizon, generator, kept_in)
        self._kept_states[state] = kept
        return result

    def _search_kept(
        self, warm_start: Tensor | None, horizon: int, generator: torch.Generator, kept: Tensor | None
    ) -> Generator[Tensor, Tensor, tuple[PlanResult, Tensor | None]]:
        """One state's search from its kept elites ``kept``; returns its result and the
        elites it keeps for its next plan."""
        mean = self.initial_mean(warm_start, horizon)
        std = self.std_tensor(self.init_std, 0.25, horizon)
        kept = kept if kept is not None and kept.shape[0] == horizon else None
        n_keep = math.ceil(self.keep_elite_fraction * self.num_elites)
        best_cost, best_seq = math.inf, mean.clone()
        stats = []
        share: float | None = None
        kept_origin: Tensor | None = None  # whether each kept elite came from this plan's proposals
        for i in range(self.iterations):
            n = self.population(i)
            noise = colored_noise(
                self.noise_beta, horizon, n, self.nu,
                generator=generator, device=self.device, dtype=self.dtype,
            )  # fmt: skip
            parts = [self.sample_gaussian_(noise, mean, std)]
            if kept is not None and n_keep > 0:
                parts.append(kept)
            if self.add_mean and i == self.iterations - 1:
                parts.append(mean.unsqueeze(1))
            samples = torch.cat(parts, dim=1) if len(parts) > 1 else parts[0]
            samples, m = self.with_proposals(samples)
            costs = yield samples
            k = min(self.num_elites, samples.shape[1])
            order = torch.argsort(costs, stable=True)[:k]
            if m:  # which candidates came from the proposals, kept elites of this plan included
                origin = torch.zeros(samples.shape[1], dtype=torch.bool, device=samples.device)
                origin[samples.shape[1] - m :] = True
                if kept is not None and n_keep > 0 and kept_origin is not None:
                    origin[n : n + kept.shape[1]] = kept_origin
                share = float(origin[order].float().mean())
                kept_origin = origin[order[:n_keep]] if n_keep > 0 else None
            elites = samples[:, order]
            elite_mean = elites.mean(dim=1)
            elite_std = (elites - elite_mean.unsqueeze(1)).square().mean(dim=1).sqrt()
            mean = self.alpha * mean + (1 - self.alpha) * elite_mean
            std = torch.clamp(self.alpha * std + (1 - self.alpha) * elite_std, min=self.min_std)
            if float(costs[order[0]]) < best_cost:
                best_cost = float(costs[order[0]])
                best_seq = elites[:, 0].clone()
            kept = elites[:, :n_keep] if n_keep > 0 else None
            stats.append(self.stats(costs, costs[order].mean(), std))
        actions = best_seq if self.return_best else self.clip(mean)
        result = PlanResult(
            actions=actions, cost=best_cost, mean=mean, std=std, iterations=stats, proposal_share=share
        )
        return result, kept.clone() if kept is not None else None


class ICEM(CEM):
    """CEM with the iCEM defaults of Pinneri et al. (2020).

    Colored noise ``beta = 2.5``, 30% of the elites kept, population decay 1.25, the
    mean added in the last iteration, and the best sequence returned. Every argument of
    :class:`CEM` can still be overridden.
    """

    def __init__(self, low: Any, high: Any, num_samples: int = 300, **kwargs: Any) -> None:
        defaults: dict[str, Any] = dict(
            noise_beta=2.5,
            keep_elite_fraction=0.3,
            population_decay=1.25,
            add_mean=True,
            return_best=True,
            iterations=4,
        )
        defaults.update(kwargs)
        super().__init__(low, high, num_samples, **defaults)
