"""Sampling planners: random shooting, CEM / iCEM and MPPI behind one interface."""

from mbplan.planners.base import Planner, make_generator
from mbplan.planners.cem import CEM, ICEM, cem_refit, colored_noise
from mbplan.planners.mppi import MPPI, mppi_weights
from mbplan.planners.random_shooting import RandomShooting

#: The planners by name; each builds itself with ``from_settings`` (see :func:`make_planner`).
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
    "make_planner",
    "mppi_weights",
]


def make_planner(
    name: str,
    action_space: object,
    *,
    samples: int,
    iterations: int | None = None,
    noise_std: float | None = None,
    temperature: float = 1.0,
    elite_fraction: float = 0.1,
    seed: int | None = None,
    device: str = "cpu",
    keep_nominal: bool = False,
) -> Planner:
    """Build a planner by name from the registry :data:`PLANNERS`
    (``PLANNERS[name].from_settings``), with the settings the CLI, the agents and the
    benchmarks share. A planner added to :data:`PLANNERS` is buildable by name here.

    Args:
        name: a key of :data:`PLANNERS` (``"random"``, ``"cem"``, ``"icem"``, ``"mppi"``).
        action_space: the env's Gymnasium action space (gives the bounds).
        samples: N per iteration (the first iteration for iCEM).
        iterations: refits per plan; CEM defaults to 5, iCEM to 4, MPPI to 1.
        noise_std: CEM's initial std or MPPI's noise std (default: a quarter of the range).
        temperature: MPPI's lambda.
        elite_fraction: CEM's and iCEM's K / N.
        seed: the planner's generator seed.
        device: ``"cpu"`` or ``"cuda"``.
        keep_nominal: keep the warm start when it beats the new plan (see
            :class:`~mbplan.planners.base.Planner`).

    Raises:
        ValueError: for an unknown planner name.
    """
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; choose one of {sorted(PLANNERS)}")
    return PLANNERS[name].from_settings(
        action_space,
        samples=samples,
        iterations=iterations,
        noise_std=noise_std,
        temperature=temperature,
        elite_fraction=elite_fraction,
        seed=seed,
        device=device,
        keep_nominal=keep_nominal,
    )
