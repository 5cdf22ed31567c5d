"""Sampling planners: random shooting, CEM / iCEM and MPPI behind one interface."""

from mbplan.planners.base import Planner, make_generator
from mbplan.planners.cem import CEM, ICEM, cem_refit, colored_noise
from mbplan.planners.mppi import MPPI, mppi_weights
from mbplan.planners.random_shooting import RandomShooting

PLANNERS: dict[str, type[Planner]] = {
    "random": RandomShooting,
    "cem": CEM,
    "icem": ICEM,
    "mppi": MPPI,
}

__all__ = [
    "CEM",
    "ICEM",
    "MPPI",
    "PLANNERS",
    "Planner",
    "RandomShooting",
    "cem_refit",
    "colored_noise",
    "make_generator",
    "mppi_weights",
]
