"""Learning loops: collect data, fit models, improve the controller."""

from mbplan.agents.pets import PETS, PETSConfig
from mbplan.agents.pilco import PILCO, PILCOConfig

__all__ = ["PETS", "PILCO", "PETSConfig", "PILCOConfig"]
