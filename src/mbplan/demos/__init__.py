"""The lecture's widgets and labs, drawn with the library's own planners and models.

``mbplan demo NAME --out DIR`` (or ``all``) writes PNGs, and a GIF where motion is the
point, and prints what each picture shows.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from mbplan.demos.lab_plots import disagreement_lab, pencil_lab, shooting_lab
from mbplan.demos.labs import lab_cem_pencil, lab_ensemble_disagreement, lab_random_shooting
from mbplan.demos.widgets import (
    Demo,
    cem_elite_fractions,
    ensemble_exploitation,
    mpc_vs_open_loop,
    mppi_temperature,
    obstacle,
)

DEMOS: dict[str, Callable[..., Demo]] = {
    "obstacle": obstacle,
    "mpc-vs-open-loop": mpc_vs_open_loop,
    "cem": cem_elite_fractions,
    "mppi-temperature": mppi_temperature,
    "ensemble": ensemble_exploitation,
    "lab-shooting": shooting_lab,
    "lab-cem-pencil": pencil_lab,
    "lab-disagreement": disagreement_lab,
}


def run_demo(name: str, out: str | Path, seed: int = 0, **kwargs: object) -> list[Demo]:
    """Draw one demo (or ``"all"``) into ``out``.

    Raises:
        ValueError: for an unknown demo name.
    """
    names = list(DEMOS) if name == "all" else [name]
    for n in names:
        if n not in DEMOS:
            raise ValueError(f"unknown demo {n!r}; choose one of: all, {', '.join(DEMOS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return [DEMOS[n](out, seed=seed, **(kwargs if n == name else {})) for n in names]


__all__ = [
    "DEMOS",
    "Demo",
    "lab_cem_pencil",
    "lab_ensemble_disagreement",
    "lab_random_shooting",
    "run_demo",
]
