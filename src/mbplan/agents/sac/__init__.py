"""Soft actor-critic (Haarnoja et al. 2018), with Stable-Baselines3's defaults.

A small package, one job per module, read in this order:

- :mod:`~mbplan.agents.sac.config`: :class:`SACConfig`, every setting;
- :mod:`~mbplan.agents.sac.networks`: the squashed Gaussian policy and the twin Q
  networks, initialised from an explicit generator;
- :mod:`~mbplan.agents.sac.learners`: the update rule, by hand-written gradients
  (:class:`SACLearner`, the fast path) or autograd (:class:`AutogradSACLearner`, the
  reference), chosen by ``SACConfig.gradients``;
- :mod:`~mbplan.agents.sac.gradients`: the chain rule through those networks;
- :class:`~mbplan.fused_adam.FusedAdamStep` (from :mod:`mbplan.fused_adam`, which the
  ensembles' fits use too): Adam steps on hand-made gradients through torch's fused
  kernel (generic, with a public-API fallback);
- :mod:`~mbplan.agents.sac.agent`: :class:`SAC`, the loop with its checkpoints (MBPO
  builds on it).
"""

from mbplan.agents.sac.agent import SAC, evaluate
from mbplan.agents.sac.config import GRADIENTS, SACConfig
from mbplan.agents.sac.learners import LEARNERS, AutogradSACLearner, SACLearner, make_learner
from mbplan.agents.sac.networks import Squashed, SquashedGaussianActor, TwinQ, squash
from mbplan.fused_adam import FusedAdamStep

__all__ = [
    "GRADIENTS",
    "LEARNERS",
    "SAC",
    "AutogradSACLearner",
    "FusedAdamStep",
    "SACConfig",
    "SACLearner",
    "Squashed",
    "SquashedGaussianActor",
    "TwinQ",
    "evaluate",
    "make_learner",
    "squash",
]
