"""Learning loops: collect data, fit models, improve the controller."""

from mbplan.agents.pets import PETS, PETSConfig

__all__ = ["PETS", "PETSConfig"]
