"""Learning loops: collect data, fit models, improve the controller."""

from mbplan.agents.pets import PETS, PETSConfig
from mbplan.agents.pilco import PILCO, PILCOConfig
from mbplan.agents.sac import SAC, SACConfig, SACLearner

__all__ = ["PETS", "PILCO", "SAC", "PETSConfig", "PILCOConfig", "SACConfig", "SACLearner"]
