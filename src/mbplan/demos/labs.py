"""The lecture's three labs as functions that return their numbers.

Each lab runs the library's own planners and models; the tests assert the lesson and
the demos draw it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from mbplan.models import LinearEnsemble, decompose_uncertainty
from mbplan.planners import RandomShooting, cem_refit

#: The noisy 1-D system of the random-shooting lab: ``x' = x0 + u + eps``.
SHOOTING_START, SHOOTING_TARGET, SHOOTING_NOISE, SHOOTING_BOUND = 0.0, 2.0, 0.3, 5.0


def noisy_outcome(u: Tensor, generator: torch.Generator) -> Tensor:
    """Where the noisy system lands for actions ``u (N,)``: ``x0 + u + N(0, 0.3^2)``."""
    return SHOOTING_START + u + SHOOTING_NOISE * torch.randn(u.shape, generator=generator)


def lab_random_shooting(
    sample_counts: tuple[int, ...] = (1, 2, 5, 10, 50, 200), trials: int = 400, seed: int = 0
) -> dict[int, dict[str, float]]:
    """Best-of-N random shooting against one random guess, on a noisy 1-D system.

    For each N, ``trials`` times: random shooting draws N actions uniformly in
    ``[-5, 5]``, rolls each once through the noisy system, keeps the one that landed
    closest to the target (the one line that matters: an argmin), then executes it for
    real; guessing once executes a single random action (its mean cost is pooled over
    ``trials * len(sample_counts)`` guesses, since it does not depend on N).

    Returns:
        ``{N: {"shooting": mean realised cost, "guess": mean realised cost}}`` with
        cost ``(x' - target)^2``.
    """
    g = torch.Generator().manual_seed(seed)
    # Guessing once does not depend on N: one pooled estimate serves every N, so the
    # gap below measures shooting alone.
    u0 = (torch.rand(trials * len(sample_counts), generator=g) * 2 - 1) * SHOOTING_BOUND
    guess = float(((noisy_outcome(u0, g) - SHOOTING_TARGET) ** 2).mean())
    out: dict[int, dict[str, float]] = {}
    for n in sample_counts:
        planner = RandomShooting([-SHOOTING_BOUND], [SHOOTING_BOUND], n, generator=g)

        def objective(actions: Tensor) -> Tensor:
            return (noisy_outcome(actions[:, 0, 0], g) - SHOOTING_TARGET) ** 2

        shoot = []
        for _ in range(trials):
            u = planner.plan(objective, horizon=1).actions[0, 0]
            shoot.append(float((noisy_outcome(u.reshape(1), g) - SHOOTING_TARGET) ** 2))
        out[n] = {"shooting": sum(shoot) / trials, "guess": guess}
    return out


@dataclass
class PencilResult:
    """One CEM refit by hand: the lecture's numbers."""

    samples: Tensor
    costs: Tensor
    elites: Tensor
    mean_before: float
    var_before: float
    mean_after: float
    var_after: float


#: The lecture's six draws from N(0, 4), rounded.
PENCIL_SAMPLES = (-1.0, 0.5, 1.5, 2.5, 3.5, 4.5)


def lab_cem_pencil(samples: tuple[float, ...] | None = None, num_elites: int = 3) -> PencilResult:
    """One CEM iteration on ``C(u) = (u - 3)^2`` from ``N(0, 4)``: the lecture's six samples and K = 3.

    Args:
        samples: the draws to refit to; the lecture's (:data:`PENCIL_SAMPLES`) by default.
        num_elites: K, how many of the cheapest to keep.

    Raises:
        ValueError: for K outside ``[1, len(samples)]`` (from :func:`cem_refit`).
    """
    u = torch.tensor(PENCIL_SAMPLES if samples is None else samples, dtype=torch.float64).unsqueeze(1)
    costs = (u[:, 0] - 3.0) ** 2
    mean, var = cem_refit(u, costs, num_elites=int(num_elites))
    elites = u[torch.argsort(costs, stable=True)[: int(num_elites)], 0]
    return PencilResult(u[:, 0], costs, elites, 0.0, 4.0, float(mean), float(var))


def pencil_draws(count: int = 6, seed: int = 0) -> tuple[float, ...]:
    """``count`` fresh draws from the lab's ``N(0, 4)``, rounded to 0.1 as the lecture rounds them."""
    g = torch.Generator().manual_seed(seed)
    return tuple(round(float(v), 1) for v in 2.0 * torch.randn(count, generator=g, dtype=torch.float64))


@dataclass
class ShootingTrial:
    """One decision of the random-shooting lab, every dart kept.

    Attributes:
        actions: ``(N,)`` the drawn actions.
        outcomes: ``(N,)`` where each landed when rolled once through the noisy system.
        chosen: the index of the argmin, the action random shooting executes.
        action: that action.
        realised: where it lands when executed for real.
        guess, guess_outcome: one random action, and where it lands.
    """

    actions: np.ndarray
    outcomes: np.ndarray
    chosen: int
    action: float
    realised: float
    guess: float
    guess_outcome: float


def shooting_trial(num_samples: int, seed: int = 0) -> ShootingTrial:
    """One decision of the random-shooting lab (N darts, the argmin, the real outcome)."""
    g = torch.Generator().manual_seed(seed)
    planner = RandomShooting([-SHOOTING_BOUND], [SHOOTING_BOUND], int(num_samples), generator=g)
    seen: dict[str, Tensor] = {}

    def objective(actions: Tensor) -> Tensor:
        seen["u"], seen["x"] = actions[:, 0, 0], noisy_outcome(actions[:, 0, 0], g)
        return (seen["x"] - SHOOTING_TARGET) ** 2

    u = planner.plan(objective, horizon=1).actions[0, 0]
    guess = (torch.rand(1, generator=g) * 2 - 1) * SHOOTING_BOUND
    return ShootingTrial(
        seen["u"].numpy(),
        seen["x"].numpy(),
        int(torch.argmin((seen["x"] - SHOOTING_TARGET) ** 2)),
        float(u),
        float(noisy_outcome(u.reshape(1), g)[0]),
        float(guess[0]),
        float(noisy_outcome(guess, g)[0]),
    )


def disagreement_ensemble(
    num_members: int = 5, data_high: float = 2.0, seed: int = 0
) -> tuple[Tensor, Tensor, LinearEnsemble]:
    """The disagreement lab's data and ensemble: lines fit by least squares on bootstraps.

    Returns:
        ``x (40, 1)``, ``y (40, 1)`` (``y = 0.5 x + sin(2x) + noise`` on ``[0, data_high]``)
        and the fitted :class:`LinearEnsemble`.

    Raises:
        ValueError: for a data range that is not positive or fewer than 2 members.
    """
    if not data_high > 0.0:
        raise ValueError(f"the data range [0, data_high] needs data_high > 0, got {data_high}")
    if int(num_members) < 2:
        raise ValueError(f"an ensemble needs at least 2 members, got {num_members}")
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(40, 1, generator=g, dtype=torch.float64) * float(data_high)
    y = 0.5 * x + torch.sin(2 * x) + 0.1 * torch.randn(40, 1, generator=g, dtype=torch.float64)
    ens = LinearEnsemble(1, 1, num_members=int(num_members), degree=1, seed=seed)
    ens.fit(x, y)
    return x, y, ens


def lab_ensemble_disagreement(
    distances: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0),
    num_members: int = 5,
    seed: int = 0,
    data_high: float = 2.0,
) -> dict[float, float]:
    """Disagreement of a linear ensemble as a query leaves the data.

    Five linear models are fit by least squares on bootstraps of 40 noisy points of
    ``y = 0.5 x + sin(2x)`` drawn on ``[0, data_high]`` (``[0, 2]`` by default); their
    disagreement (the variance of their predictions) is measured at ``data_high + d``
    for each distance ``d`` past the data.

    Returns:
        ``{d: epistemic variance}``.
    """
    _, _, ens = disagreement_ensemble(num_members, data_high, seed)
    q = torch.tensor([[data_high + d] for d in distances], dtype=torch.float64)
    _, epistemic = decompose_uncertainty(*ens.predict(q))
    return {d: float(v) for d, v in zip(distances, epistemic[:, 0], strict=True)}
