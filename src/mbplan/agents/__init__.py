"""Learning loops: collect data, fit models, improve the controller.

Every agent is a :class:`~mbplan.agents.loop.RunLoop` (the shared run loop) found by
name in the agent registry (:mod:`mbplan.agents.registry`), which a package extends
through the ``mbplan.agents`` entry-point group.
"""

from mbplan.agents.loop import RunLoop
from mbplan.agents.mbpo import MBPO, MBPOConfig
from mbplan.agents.pets import PETS, PETSConfig
from mbplan.agents.pilco import PILCO, PILCOConfig
from mbplan.agents.registry import ENTRY_POINT_GROUP, agent_named, agents, register_agent
from mbplan.agents.sac import SAC, SACConfig, SACLearner
from mbplan.agents.trained import load_trained
from mbplan.agents.vmpc import ValueMPC, ValueMPCConfig

for _agent in (PETS, PILCO, SAC, MBPO, ValueMPC):
    register_agent(_agent)

__all__ = [
    "ENTRY_POINT_GROUP",
    "MBPO",
    "PETS",
    "PILCO",
    "SAC",
    "MBPOConfig",
    "PETSConfig",
    "PILCOConfig",
    "RunLoop",
    "SACConfig",
    "SACLearner",
    "ValueMPC",
    "ValueMPCConfig",
    "agent_named",
    "agents",
    "load_trained",
    "register_agent",
]
