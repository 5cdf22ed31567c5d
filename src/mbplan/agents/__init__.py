"""Learning loops: collect data, fit models, improve the controller."""

from mbplan.agents.mbpo import MBPO, MBPOConfig
from mbplan.agents.pets import PETS, PETSConfig
from mbplan.agents.pilco import PILCO, PILCOConfig
from mbplan.agents.sac import SAC, SACConfig, SACLearner
from mbplan.agents.trained import load_trained
from mbplan.agents.vmpc import ValueMPC, ValueMPCConfig

__all__ = [
    "MBPO",
    "PETS",
    "PILCO",
    "SAC",
    "MBPOConfig",
    "PETSConfig",
    "PILCOConfig",
    "SACConfig",
    "SACLearner",
    "ValueMPC",
    "ValueMPCConfig",
    "load_trained",
]
