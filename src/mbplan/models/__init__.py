"""Learned dynamics models with honest uncertainty."""

from mbplan.models.base import DynamicsModel, Regressor, decompose_uncertainty
from mbplan.models.ensemble import MLPModel, ProbabilisticEnsemble
from mbplan.models.gp import GaussianProcess, GPError
from mbplan.models.learned_task import LearnedTask
from mbplan.models.linear import LinearEnsemble
from mbplan.models.simulator import MujocoSimulator

__all__ = [
    "DynamicsModel",
    "GPError",
    "GaussianProcess",
    "LearnedTask",
    "LinearEnsemble",
    "MLPModel",
    "MujocoSimulator",
    "ProbabilisticEnsemble",
    "Regressor",
    "decompose_uncertainty",
]
