"""Shared types: callables with documented shapes and the planner's result.

Every tensor is batch-first unless a name says otherwise (``time_major`` buffers are
``(H, N, ...)``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

#: ``objective(actions (N, H, nu)) -> costs (N,)``; lower is better.
Objective = Callable[[Tensor], Tensor]
#: ``dynamics(state (B, nx), action (B, nu)) -> next_state (B, nx)``.
Dynamics = Callable[[Tensor, Tensor], Tensor]
#: ``cost(state (B, nx), action (B, nu), next_state (B, nx)) -> (B,)``.
StepCost = Callable[[Tensor, Tensor, Tensor], Tensor]
#: ``terminal_cost(state (B, nx)) -> (B,)``, an estimate of the cost-to-go V(x_H).
TerminalCost = Callable[[Tensor], Tensor]
#: ``terminated(next_state (B, nx)) -> (B,) bool``.
Termination = Callable[[Tensor], Tensor]


#: State ``b`` of a batch draws from a generator seeded with its owner's seed + this x b.
STATE_SEED_STRIDE = 7919


def state_generators(kept: list[torch.Generator], batch: int) -> list[torch.Generator]:
    """The generators of a batch's ``batch`` states, one per state, made once and kept.

    ``kept[0]`` is the owner's own generator (so a batch of one draws exactly what the
    unbatched call draws); state ``b``'s is seeded with its initial seed +
    ``STATE_SEED_STRIDE b``. ``kept`` is extended in place, so each state's draws go on
    from call to call. Planners and trajectory sampling share this rule.
    """
    base = int(kept[0].initial_seed())
    while len(kept) < batch:
        g = torch.Generator(device=kept[0].device)
        g.manual_seed((base + STATE_SEED_STRIDE * len(kept)) % 2**63)
        kept.append(g)
    return kept[:batch]


class PlanningError(ValueError):
    """Raised when a planner cannot return a valid plan (e.g. every cost is NaN)."""


@dataclass
class IterationStats:
    """Diagnostics of one planner iteration.

    Attributes:
        best_cost: lowest valid cost among this iteration's samples.
        mean_cost: mean of the valid costs.
        elite_cost: mean cost of the samples that drove the update (CEM's elites,
            MPPI's weighted mean cost, random shooting's best).
        std: mean of the sampling std over time and action dimensions.
        num_samples: how many sequences were evaluated.
        num_invalid: how many costs were NaN or inf.
        ess: MPPI's effective sample size ``1 / sum(w_i^2)``; ``None`` elsewhere.
    """

    best_cost: float
    mean_cost: float
    elite_cost: float
    std: float
    num_samples: int
    num_invalid: int
    ess: float | None = None


@dataclass
class PlanResult:
    """What a planner returns.

    Attributes:
        actions: ``(H, nu)`` the chosen action sequence, inside the bounds.
        cost: the objective's value of ``actions`` when it was evaluated (the best
            sample's cost for planners that return a sample; for planners that return
            a mean, the cost of the best sample seen, since the mean itself is not
            re-evaluated).
        mean: ``(H, nu)`` the final mean of the sampling distribution.
        std: ``(H, nu)`` the final std of the sampling distribution.
        iterations: per-iteration diagnostics, oldest first.
        samples: when requested, one ``(N_i, H, nu)`` tensor per iteration.
        sample_costs: when requested, the matching ``(N_i,)`` costs (invalid ones as
            ``inf``).
        nominal_cost: with ``keep_nominal``, the cost of the warm start it was
            compared with (``cost`` is then the chosen plan's evaluated cost).
        kept_nominal: whether the warm start won that comparison and was returned.
        proposal_share: with ``proposals``, how much of the final plan came from them:
            CEM's share of the last iteration's elites, MPPI's share of the last
            iteration's weight, random shooting's 1 or 0 (whether one won); None
            without proposals.
    """

    actions: Tensor
    cost: float
    mean: Tensor
    std: Tensor
    iterations: list[IterationStats] = field(default_factory=list)
    samples: list[Tensor] | None = None
    sample_costs: list[Tensor] | None = None
    nominal_cost: float | None = None
    kept_nominal: bool = False
    proposal_share: float | None = None

    @property
    def first_action(self) -> Tensor:
        """``(nu,)`` the action MPC executes."""
        return self.actions[0]


def in_dtype(t: Tensor, dtype: torch.dtype) -> Tensor:
    """``t.to(dtype)``, without the call where ``t`` is already in it (the same tensor
    either way; a no-op ``to`` costs about a microsecond, a few a forward on the hot paths)."""
    return t if t.dtype == dtype else t.to(dtype)


def all_finite(t: Tensor) -> bool:
    """Whether every entry of ``t`` is finite (no NaN, no inf); True for an empty tensor.

    The largest magnitude is finite exactly when every entry is (a NaN propagates through
    the max): one reduction and one read, where ``torch.isfinite(t).all()`` takes five
    kernels, a few microseconds that every plan paid on its checks.
    """
    if t.is_complex():  # |z| of a finite z can overflow: test the parts
        return bool(torch.isfinite(t).all())
    if t.numel() == 0 or not t.is_floating_point():
        return True
    return float(t.abs().max()) < math.inf


def as_tensor(x: object, *, device: torch.device | str | None, dtype: torch.dtype, name: str) -> Tensor:
    """Convert array-like input to a tensor, refusing NaN and inf with a named error.

    Args:
        x: a tensor, array or nested sequence.
        device: target device.
        dtype: target dtype.
        name: how the error message calls this input.

    Returns:
        The tensor on ``device`` with ``dtype``.
    """
    t = torch.as_tensor(x, device=device, dtype=dtype)
    if not all_finite(t):
        raise ValueError(f"{name} holds NaN or inf: {t}")
    return t
