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
    """Build a planner by name with the settings the CLI and benchmarks share.

    Args:
        name: ``"random"``, ``"cem"``, ``"icem"`` or ``"mppi"``.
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
    common: dict = dict(seed=seed, device=device, keep_nominal=keep_nominal)
    if name == "random":
        return RandomShooting.from_space(action_space, num_samples=samples, **common)
    if name in ("cem", "icem"):
        cls = CEM if name == "cem" else ICEM
        extra = {} if iterations is None else {"iterations": iterations}
        return cls.from_space(
            action_space,
            num_samples=samples,
            init_std=noise_std,
            elite_fraction=elite_fraction,
            **extra,
            **common,
        )
    if name == "mppi":
        return MPPI.from_space(
            action_space,
            num_samples=samples,
            noise_std=noise_std,
            temperature=temperature,
            iterations=iterations or 1,
            **common,
        )
    raise ValueError(f"unknown planner {name!r}; choose one of {sorted(PLANNERS)}")
