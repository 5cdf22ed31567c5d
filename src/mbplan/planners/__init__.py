"""Sampling planners: random shooting, CEM / iCEM and MPPI behind one interface."""

from typing import Any

from mbplan.planners.base import BatchPlanResult, Planner, make_generator
from mbplan.planners.cem import CEM, ICEM, cem_refit, colored_noise
from mbplan.planners.mppi import MPPI, mppi_weights
from mbplan.planners.random_shooting import RandomShooting

PLANNERS: dict[str, type[Planner]] = {
    "random": RandomShooting,
    "cem": CEM,
    "icem": ICEM,
    "mppi": MPPI,
}
"""The planners by name; each builds itself with ``from_settings`` (see :func:`make_planner`)."""


def batch_planners() -> list[str]:
    """The names of the planners in :data:`PLANNERS` that plan many states in one call
    (:meth:`~mbplan.planners.base.Planner.plan_batch`)."""
    return sorted(name for name, cls in PLANNERS.items() if cls.plans_batches())


__all__ = [
    "BatchPlanResult",
    "CEM",
    "ICEM",
    "MPPI",
    "PLANNERS",
    "Planner",
    "RandomShooting",
    "batch_planners",
    "cem_refit",
    "colored_noise",
    "make_generator",
    "make_planner",
    "mppi_weights",
]


def make_planner(name: str, action_space: object, **settings: Any) -> Planner:
    """Build a planner by name from the registry :data:`PLANNERS`
    (``PLANNERS[name].from_settings``), with the settings the CLI, the agents and the
    benchmarks share. A planner added to :data:`PLANNERS` is buildable by name here.

    Args:
        name: a key of :data:`PLANNERS` (``"random"``, ``"cem"``, ``"icem"``, ``"mppi"``).
        action_space: the env's Gymnasium action space (gives the bounds).
        **settings: the keywords of :meth:`~mbplan.planners.base.Planner.from_settings`
            (``samples``, ``iterations``, ``noise_std``, ``temperature``,
            ``elite_fraction``, ``seed``, ``device``, ``keep_nominal``).

    Raises:
        ValueError: for an unknown planner name.
    """
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; choose one of {sorted(PLANNERS)}")
    return PLANNERS[name].from_settings(action_space, **settings)
