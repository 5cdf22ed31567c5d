"""Learned dynamics models with honest uncertainty."""

from mbplan.models.base import DynamicsModel, Regressor, decompose_uncertainty
from mbplan.models.ensemble import MLPModel, ProbabilisticEnsemble
from mbplan.models.linear import LinearEnsemble
from mbplan.models.simulator import MujocoSimulator

__all__ = [
    "DynamicsModel",
    "LinearEnsemble",
    "MLPModel",
    "MujocoSimulator",
    "ProbabilisticEnsemble",
    "Regressor",
    "decompose_uncertainty",
]
